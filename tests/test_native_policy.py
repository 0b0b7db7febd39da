"""actor.policy_kernel: the compiled forward pass acts as the torch actor does (any row count, any
width), draws the numpy path's noise, repeats its bits, and where no compiler works "auto" falls back
to numpy while "native" stops the actor at start naming the key."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.native_helpers import start_without_compiler
from trend_core import native_build, native_policy
from trend_core.config import ConfigError
from trend_core.sac import Actor, NumpyPolicy

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(native_policy.load()[0] is None, reason="no C compiler for the native kernel")


def _actor(hidden: int, act_dim: int = 4, obs_dim: int = 39) -> Actor:
    torch.manual_seed(0)
    return Actor(obs_dim, act_dim, hidden=hidden, layers=3, log_std_min=-5, log_std_max=2)


@pytest.mark.parametrize("hidden,act_dim", [(64, 4), (40, 3), (256, 4)])
@pytest.mark.parametrize("rows", [1, 3, 4, 5, 9])
def test_the_native_kernel_acts_as_the_torch_actor_at_any_row_count_and_width(hidden, act_dim, rows):
    actor = _actor(hidden, act_dim)
    obs = np.random.default_rng(rows).standard_normal((rows, 39)).astype(np.float32)
    noise = np.random.default_rng(rows + 1).standard_normal((rows, act_dim)).astype(np.float32)
    with torch.no_grad():
        mu, log_std = actor(torch.as_tensor(obs))
    expect = torch.tanh(mu + log_std.exp() * torch.as_tensor(noise)).numpy()
    pol = NumpyPolicy(actor.state_dict(), -5, 2, kernel="native")
    np.testing.assert_allclose(pol.mean_action(obs), torch.tanh(mu).numpy(), atol=1e-5)
    m, ls = pol._forward(obs)
    np.testing.assert_allclose(m, mu.numpy(), atol=1e-5)
    np.testing.assert_allclose(ls, log_std.numpy(), atol=1e-5)
    np.testing.assert_allclose(pol.sample(obs, noise), expect, atol=1e-5)
    # one observation, not a batch: shapes as the numpy path gives them
    assert pol.mean_action(obs[0]).shape == (act_dim,) and pol.sample(obs[0], noise[0]).shape == (act_dim,)
    np.testing.assert_allclose(pol.sample(obs[0], noise[0]), expect[0], atol=1e-5)


def test_it_draws_the_numpy_path_s_noise_and_repeats_its_own_bits():
    state = _actor(256).state_dict()
    obs = np.random.default_rng(0).standard_normal((4, 39)).astype(np.float32)
    native, plain = NumpyPolicy(state, -5, 2, seed=7, kernel="native"), NumpyPolicy(state, -5, 2, seed=7)
    for _ in range(3):  # the same generator, consumed alike: the same actions up to rounding
        np.testing.assert_allclose(native.sample(obs), plain.sample(obs), atol=1e-5)
    a, b = NumpyPolicy(state, -5, 2, seed=7, kernel="native"), NumpyPolicy(state, -5, 2, seed=7, kernel="native")
    for _ in range(3):
        np.testing.assert_array_equal(a.sample(obs), b.sample(obs))
    first = a.mean_action(obs)
    a.sample(obs[:2])  # another row count between: its own buffers, the 4-row answer unchanged
    np.testing.assert_array_equal(a.mean_action(obs), first)
    # a row's bits do not depend on its batch: rows in a 4-row block, left over, or alone agree
    five = np.concatenate([obs, obs[2:3]])
    alone = [a.mean_action(o) for o in five]
    np.testing.assert_array_equal(a.mean_action(five), np.stack(alone))
    np.testing.assert_array_equal(a.mean_action(five)[4], a.mean_action(five)[2])
    with pytest.raises(ValueError, match="noise"):
        a.sample(obs, np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match="kernel"):
        NumpyPolicy(state, -5, 2, kernel="blas")


def _without_compiler(monkeypatch) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    native_policy.load.cache_clear()


def test_without_a_compiler_auto_acts_through_numpy_and_native_is_a_config_error(monkeypatch):
    _without_compiler(monkeypatch)
    try:
        fn, why = native_policy.load()
        assert fn is None and "/nonexistent/cc" in why
        with pytest.warns(RuntimeWarning, match="numpy"):
            assert native_policy.resolve("auto") == "numpy"
        with pytest.raises(ConfigError, match="actor.policy_kernel"):
            native_policy.resolve("native")
        assert native_policy.resolve("numpy") == "numpy"
    finally:
        monkeypatch.undo()
        native_policy.load.cache_clear()
    assert native_policy.resolve("auto") == "native"


def _cli(args: list[str], tmp_path: Path, **env: str) -> subprocess.CompletedProcess:
    full = {**os.environ, "TREND_CACHE_DIR": str(tmp_path / "cache"), **env}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=full, capture_output=True, text=True,
                          timeout=120)


def test_the_build_is_cached_per_machine_and_an_actor_without_a_compiler_stops_naming_the_key(tmp_path):
    probe = "from trend_core.native_policy import load; fn, why = load(); print(fn is not None, why)"
    assert _cli(["-c", probe], tmp_path).stdout.startswith("True")
    built = sorted((tmp_path / "cache" / "native").glob("policy-*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    assert _cli(["-c", probe], tmp_path).stdout.startswith("True")  # loaded, not rebuilt
    assert built[0].stat().st_mtime_ns == stamp and len(list(built[0].parent.iterdir())) == 1

    r, effective = start_without_compiler(tmp_path, "actor", "actor.policy_kernel", "--episodes", "1")
    assert r.returncode == 2, r.stderr[-1500:]
    assert "actor.policy_kernel" in r.stderr and "/nonexistent/cc" in r.stderr
    assert effective["actor"]["policy_kernel"] == "native"


def test_a_cache_directory_others_can_write_to_is_passed_over(tmp_path, monkeypatch):
    shared = tmp_path / "shared" / "native"
    shared.mkdir(parents=True)
    shared.chmod(0o777)  # anyone could plant a library here
    monkeypatch.setenv("TREND_CACHE_DIR", str(tmp_path / "shared"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert native_build.cache_dir() == tmp_path / "home" / ".cache" / "trend" / "native"
    (tmp_path / "shared" / "native").chmod(0o700)
    assert native_build.cache_dir() == shared
