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
