"""The reward ensemble's compiled forward: the same training as eager, and eager where the
machine cannot compile (no working C++ compiler)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import torch

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble
from trend_core.reward_training import PreferenceDataset, RewardTrainer

ROOT = Path(__file__).resolve().parents[1]


def _data(n: int = 64) -> PreferenceDataset:
    rng = np.random.default_rng(0)
    d = PreferenceDataset(5, 2, 6, n)
    obs = rng.normal(size=(n, 2, 6, 5)).astype(np.float32)
    d.add(obs, rng.uniform(-1, 1, (n, 2, 6, 2)).astype(np.float32), (obs[:, 1, :, 0].sum(1) > obs[:, 0, :, 0].sum(
        1)).astype(np.float32))
    return d


def _trained(compile_: bool) -> RewardTrainer:
    cfg = RewardConfig(hidden=16, layers=2, batch_size=16, epochs=2, early_stop_acc=1.0, compile=compile_)
    tr = RewardTrainer(RewardEnsemble(5, 2, 3, 16, 2, seed=0), cfg, SelectionConfig(method="tri"),
                       torch.device("cpu"), seed=0)
    tr.train_round(_data())
    return tr


def test_compiled_reward_training_ends_where_eager_training_ends():
    compiled, eager = _trained(True), _trained(False)
    assert compiled._forward_each.state == "compiled" and eager._forward_each.state == "eager"
    for a, b in zip(compiled.ensemble.parameters(), eager.ensemble.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_without_a_working_cxx_compiler_reward_training_runs_eagerly_and_says_so(tmp_path):
    script = textwrap.dedent("""
        import torch
        from tests.test_kernels import _trained
        compiled, eager = _trained(True), _trained(False)
        same = all(torch.equal(a, b) for a, b in zip(compiled.ensemble.parameters(), eager.ensemble.parameters()))
        print(compiled._forward_each.state, same)
    """)
    env = dict(os.environ, CXX="/bin/false", TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "inductor"),
               TORCHINDUCTOR_FX_GRAPH_CACHE="0", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["eager", "True"]  # the fallback is the eager run, bit for bit
    assert "torch.compile unavailable here" in out.stderr


def _sac_after_updates(compile_: bool, n: int = 12, seed: int = 0):
    """A small SAC+BC agent with every actor term on (q_normalize, the prior, the BC term), after n
    updates on fixed batches; the batch sizes change as the demo share does in a run."""
    from trend_core.config import SACConfig
    from trend_core.sac import SAC

    torch.manual_seed(seed)
    sac = SAC(6, 2, SACConfig(hidden=32, layers=2, critic_layernorm=True, compile=compile_), torch.device("cpu"))
    sac.snapshot_prior()
    g = torch.Generator().manual_seed(1)
    for i in range(n):
        rows, demo = 24 - i % 3, 8 + i % 3  # varying shapes, as alpha(t) moves rows between the two
        batch = {"obs": torch.randn(rows, 6, generator=g), "act": torch.rand(rows, 2, generator=g) * 2 - 1,
                 "next_obs": torch.randn(rows, 6, generator=g), "reward": torch.randn(rows, generator=g),
                 "not_done": torch.ones(rows)}
        info = sac.update(batch, batch["obs"], torch.randn(demo, 6, generator=g),
                          torch.rand(demo, 2, generator=g) * 2 - 1, lambda_bc=4.0 - 0.1 * i, q_normalize=True,
                          prior_weight=1.0 - 0.05 * i)
    return sac, info


def test_compiled_sac_updates_end_where_eager_updates_end():
    compiled, info_c = _sac_after_updates(True)
    eager, info_e = _sac_after_updates(False)
    assert compiled._critic_loss_fn.state == "compiled" and compiled._actor_loss_fn.state == "compiled"
    assert eager._critic_loss_fn.state == "eager"
    assert set(info_c) == set(info_e) >= {"critic_loss", "actor_loss", "bc_loss", "prior_loss", "q_scale", "alpha"}
    for a, b in zip(compiled.state_dict()["actor"].values(), eager.state_dict()["actor"].values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
    for a, b in zip(compiled.critic.parameters(), eager.critic.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_compiled_sac_repeats_bit_for_bit_with_the_same_seed():
    a, _ = _sac_after_updates(True, seed=3)
    b, _ = _sac_after_updates(True, seed=3)
    c, _ = _sac_after_updates(True, seed=4)
    assert all(torch.equal(x, y) for x, y in zip(a.actor.parameters(), b.actor.parameters(), strict=True))
    assert all(torch.equal(x, y) for x, y in zip(a.critic.parameters(), b.critic.parameters(), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a.actor.parameters(), c.actor.parameters(), strict=True))


def test_without_a_working_cxx_compiler_sac_runs_eagerly_and_says_so(tmp_path):
    script = textwrap.dedent("""
        import torch
        from tests.test_kernels import _sac_after_updates
        compiled, _ = _sac_after_updates(True)
        eager, _ = _sac_after_updates(False)
        same = all(torch.equal(a, b) for a, b in zip(compiled.actor.parameters(), eager.actor.parameters()))
        print(compiled._critic_loss_fn.state, compiled._actor_loss_fn.state, same)
    """)
    env = dict(os.environ, CXX="/bin/false", TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "inductor"),
               TORCHINDUCTOR_FX_GRAPH_CACHE="0", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-3:] == ["eager", "eager", "True"]  # the fallback is the eager run, bit for bit
    assert "running SAC's critic loss eagerly" in out.stderr


_WEIGHTS_DIGEST = textwrap.dedent("""
    import hashlib, sys
    import torch
    import trend_core.kernels as kernels
    if sys.argv[1] == "unpatched":
        kernels._let_gcc_vectorise_loops = lambda: None
    from tests.test_kernels import _sac_after_updates
    sac, _ = _sac_after_updates(True)
    assert sac._actor_loss_fn.state == "compiled"
    h = hashlib.sha256()
    for p in [*sac.actor.parameters(), *sac.critic.parameters()]:
        h.update(p.detach().numpy().tobytes())
    from torch._inductor import cpp_builder
    flags = cpp_builder._get_optimization_cflags("g++")[0]
    print(h.hexdigest(), "fno-tree-loop-vectorize" in flags)
""")


def test_letting_gcc_vectorise_inductors_loops_changes_no_result(tmp_path):
    out = {}
    for mode in ("patched", "unpatched"):
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path / mode), TORCHINDUCTOR_FX_GRAPH_CACHE="0",
                   PYTHONPATH=str(ROOT))
        run = subprocess.run([sys.executable, "-c", _WEIGHTS_DIGEST, mode], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
        out[mode] = run.stdout.split()[-2:]
    assert out["patched"][1] == "False" and out["unpatched"][1] == "True"  # the flag is gone only when patched
    assert out["patched"][0] == out["unpatched"][0]  # and the weights are the same, bit for bit
