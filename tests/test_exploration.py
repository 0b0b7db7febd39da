"""Coloured exploration noise (sac.noise_beta): its statistics, how the policies take it, and that a
run acting with it repeats and resumes exactly."""

import numpy as np
import pytest
import torch

from tests.test_train import _cfg, kill_and_resume
from trend_core.driver import Trainer
from trend_core.exploration import EpisodeNoise, colored_noise
from trend_core.runfolder import RunFolder
from trend_core.sac import SAC, Actor, NumpyPolicy


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
@pytest.mark.parametrize("steps", [500, 501])
def test_coloured_noise_is_standard_normal_per_step_with_the_spectrum_it_is_asked_for(beta, steps):
    rng = np.random.default_rng(0)
    seqs = np.stack([colored_noise(beta, steps, 2, rng) for _ in range(400)])  # (400, steps, 2)
    assert seqs.shape == (400, steps, 2) and seqs.dtype == np.float32
    assert abs(seqs.var() - 1.0) < 0.05 and abs(seqs.mean()) < 0.05
    power = (np.abs(np.fft.rfft(seqs, axis=1)) ** 2).mean((0, 2))
    f = np.fft.rfftfreq(steps)
    slope = np.polyfit(np.log(f[1:-1]), np.log(power[1:-1]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.05)


def test_pink_noise_moves_the_sum_of_a_hundred_steps_further_than_white_noise():
    """The point of colouring: the same per-step spread, a larger drift over an episode's stretch."""
    rng = np.random.default_rng(1)

    def drift(beta):
        return np.std([colored_noise(beta, 500, 1, rng)[200:300].sum() for _ in range(300)])

    white, pink, red = drift(0.0), drift(1.0), drift(2.0)
    assert white == pytest.approx(10.0, rel=0.15)  # sqrt(100) for independent steps
    assert pink > 3 * white and red > 1.2 * pink


def test_episode_noise_hands_out_one_fresh_sequence_an_episode_in_order():
    noise = EpisodeNoise(1.0, 3, 50, np.random.default_rng(5))
    noise.start()
    first = np.stack([noise.next() for _ in range(50)])
    past_end = noise.next()
    noise.start()
    second = np.stack([noise.next() for _ in range(50)])
    again = EpisodeNoise(1.0, 3, 50, np.random.default_rng(5))
    again.start()
    np.testing.assert_array_equal(first, np.stack([again.next() for _ in range(50)]))
    assert past_end.shape == (3,) and not np.allclose(first, second)


def test_both_policies_act_as_tanh_of_mean_plus_std_times_the_given_noise():
    torch.manual_seed(0)
    actor = Actor(39, 4, hidden=64, layers=3, log_std_min=-5, log_std_max=2)
    obs = np.random.default_rng(0).standard_normal((3, 39)).astype(np.float32)
    noise = np.random.default_rng(1).standard_normal((3, 4)).astype(np.float32)
    with torch.no_grad():
        mu, log_std = actor(torch.as_tensor(obs))
    expect = torch.tanh(mu + log_std.exp() * torch.as_tensor(noise)).numpy()
    npol = NumpyPolicy(actor.state_dict(), -5, 2, seed=3)
    np.testing.assert_allclose(npol.sample(obs, noise), expect, atol=1e-5)
    np.testing.assert_allclose(npol.sample(obs[0], noise[0]), expect[0], atol=1e-5)
    sac = SAC(39, 4, _cfg().sac.model_copy(update={"hidden": 64, "layers": 3}), torch.device("cpu"))
    sac.actor.load_state_dict(actor.state_dict())
    before = torch.get_rng_state()
    np.testing.assert_allclose(sac.act(obs[1], noise=noise[1]), expect[1], atol=1e-6)
    assert torch.equal(torch.get_rng_state(), before)  # the given noise replaces torch's draw


def _pink(total_steps: int = 400, **train):
    cfg = _cfg(total_steps=total_steps, **train)
    return cfg.model_copy(update={"sac": cfg.sac.model_copy(update={"noise_beta": 1.0})})


def _train_rows(run):
    return [(r["env_steps"], r["action_sum"], r["episode_return"]) for r in RunFolder(run).read_metrics("train")]


def test_a_pink_noise_run_repeats_bit_for_bit_acts_otherwise_than_white_and_resumes_exactly(tmp_path):
    for name in ("a", "b"):
        t = Trainer(_pink(600, checkpoint_keep=10), tmp_path / name, progress=False)
        t.train()
        t.close()
    white = Trainer(_cfg(total_steps=600, checkpoint_keep=10), tmp_path / "white", progress=False)
    white.train()
    white.close()
    assert _train_rows(tmp_path / "a") == _train_rows(tmp_path / "b")
    assert [r[1] for r in _train_rows(tmp_path / "a")] != [r[1] for r in _train_rows(tmp_path / "white")]

    kill_and_resume(lambda: _pink(600, checkpoint_keep=10), tmp_path / "killed")
    assert _train_rows(tmp_path / "killed") == _train_rows(tmp_path / "a")
    def evals(run):
        return [(r["env_steps"], r["success_rate"], r["mean_return"]) for r in RunFolder(run).read_metrics("eval")]

    assert evals(tmp_path / "killed") == evals(tmp_path / "a")


def test_a_noise_colour_outside_its_range_stops_the_config_naming_the_key():
    from trend_core.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="sac.noise_beta"):
        load_config(environ={}, overrides={"sac": {"noise_beta": -1}})


def test_the_exploration_probe_reports_each_colour_on_a_runs_checkpoint(tmp_path):
    """scripts/exploration_probe.py on a real (tiny) run's checkpoint: one JSON line per colour, the
    same episodes for each, so white noise twice gives the same figures."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    t = Trainer(_cfg(total_steps=200), tmp_path / "run", progress=False)
    t.train()
    t.close()
    script = Path(__file__).resolve().parents[1] / "scripts" / "exploration_probe.py"
    out = subprocess.run([sys.executable, str(script), str(tmp_path / "run"), "200", "--episodes", "2",
                          "--object-x-min", "-1", "--betas", "0", "1", "0"],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [r["beta"] for r in rows] == [0.0, 1.0, 0.0]
    for r in rows:
        assert r["env_steps"] == 200 and r["episodes"] == 2
        assert 0 <= r["success"] <= 1 and 0 <= r["within_2cm"] <= 1 and r["hand_x_gap_median"] >= 0
    assert rows[0] == rows[2]
