"""The batched reward ensemble is K independent reward models: same init, same outputs, and one
Adam step of the summed losses is each model's own Adam step; old per-model checkpoints resume."""

import numpy as np
import torch

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import RewardEnsemble, RewardModel, preference_loss, segment_returns
from trend_core.reward_training import PreferenceDataset, RewardTrainer

OBS, ACT, H, K = 5, 2, 6, 3


def _models(seed: int) -> list[RewardModel]:
    out = []
    for i in range(K):
        torch.manual_seed(seed * 1000 + i)
        out.append(RewardModel(OBS, ACT, 16, 2))
    return out


def _data(n: int = 48) -> PreferenceDataset:
    rng = np.random.default_rng(0)
    d = PreferenceDataset(OBS, ACT, H, n)
    obs = rng.normal(size=(n, 2, H, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2, H, ACT)).astype(np.float32)
    y = rng.integers(0, 2, n).astype(np.float32)
    d.add(obs, act, y, y)
    return d


def test_each_member_starts_as_the_reward_model_of_its_seed_and_computes_the_same_rewards():
    ens, models = RewardEnsemble(OBS, ACT, K, 16, 2, seed=3), _models(3)
    obs, act = torch.randn(4, 2, H, OBS), torch.randn(4, 2, H, ACT)
    together = ens(obs, act)
    for i, m in enumerate(models):
        torch.testing.assert_close(together[i], m(obs, act), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ens.members[i](obs, act), m(obs, act), rtol=1e-5, atol=1e-6)


def _reference_epoch(models: list[RewardModel], opts: list[torch.optim.Adam], data: PreferenceDataset,
                     rng: np.random.Generator, bs: int) -> None:
    """What training without selection means, one model at a time: model k on its own order."""
    perms = [rng.permutation(len(data)) for _ in range(K)]
    for start in range(0, len(data), bs):
        for k, (m, opt) in enumerate(zip(models, opts, strict=True)):
            idx = perms[k][start:start + bs]
            loss = preference_loss(segment_returns(m, torch.as_tensor(data.obs[idx]), torch.as_tensor(
                data.act[idx])), torch.as_tensor(data.y[idx])).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()


def test_training_the_members_together_equals_training_each_alone_and_an_old_checkpoint_resumes():
    data, bs = _data(), 16
    cfg = RewardConfig(hidden=16, layers=2, batch_size=bs, epochs=1, early_stop_acc=1.0, lr=1e-3)
    trainer = RewardTrainer(RewardEnsemble(OBS, ACT, K, 16, 2, seed=0), cfg, SelectionConfig(method="none"),
                            torch.device("cpu"), seed=0)
    models = _models(0)
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in models]
    ref_rng = np.random.default_rng(0)  # the trainer's own RNG starts from the same seed
    trainer.train_epoch(data, 0)
    _reference_epoch(models, opts, data, ref_rng, bs)
    obs, act = torch.as_tensor(data.obs[:8]), torch.as_tensor(data.act[:8])
    with torch.no_grad():
        for i, m in enumerate(models):
            torch.testing.assert_close(trainer.ensemble.members[i](obs, act), m(obs, act), rtol=1e-4, atol=1e-5)

    # A checkpoint in the layout from before the batched ensemble: K RewardModels, K Adam states.
    old_weights = {f"members.{i}.{k}": v for i, m in enumerate(models) for k, v in m.state_dict().items()}
    old_trainer = {"opts": [o.state_dict() for o in opts], "rng": ref_rng.bit_generator.state, "epochs_done": 1,
                   "cache": np.full((K, len(data)), np.nan, np.float32), "rounds": 0, "selector": {}}
    resumed = RewardTrainer(RewardEnsemble(OBS, ACT, K, 16, 2, seed=9), cfg, SelectionConfig(method="none"),
                            torch.device("cpu"), seed=9)
    resumed.ensemble.load_state_dict(old_weights)
    resumed.load_state_dict(old_trainer)
    resumed.train_epoch(data, 1)
    _reference_epoch(models, opts, data, ref_rng, bs)  # the moments carried over: same next epoch
    with torch.no_grad():
        for i, m in enumerate(models):
            torch.testing.assert_close(resumed.ensemble.members[i](obs, act), m(obs, act), rtol=1e-4, atol=1e-5)
