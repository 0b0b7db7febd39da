"""Training the reward ensemble on labelled pairs with a selector (one reward round).

Each model draws its own minibatch order (diversity through sample order, as the paper asks).
For model k's minibatch the selector ranks the pairs with every model's loss on that same
minibatch, so "peer j's small-loss pairs" are always judged on the data model k is about to use.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.reward import (
    RewardEnsemble,
    binary_preference_loss,
    preference_loss,
    prob_second_preferred,
    segment_returns,
)
from trend_core.selection import make_selector


class PreferenceDataset:
    """Growing store of labelled pairs: segments (obs, act), label y, and (if known) the truth."""

    def __init__(self, obs_dim: int, act_dim: int, seg_len: int, capacity: int = 100_000):
        self.obs = np.zeros((capacity, 2, seg_len, obs_dim), np.float32)
        self.act = np.zeros((capacity, 2, seg_len, act_dim), np.float32)
        self.y = np.zeros(capacity, np.float32)
        self.y_true = np.full(capacity, np.nan, np.float32)  # NaN when the truth is unknown
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def add(self, obs: np.ndarray, act: np.ndarray, y: np.ndarray, y_true: np.ndarray | None = None) -> None:
        m = len(y)
        if self.n + m > len(self.y):
            raise OverflowError(f"preference dataset full ({len(self.y)} pairs)")
        sl = slice(self.n, self.n + m)
        self.obs[sl], self.act[sl], self.y[sl] = obs, act, y
        if y_true is not None:
            self.y_true[sl] = y_true
        self.n += m

    def state_dict(self) -> dict:
        n = self.n
        return {"obs": self.obs[:n].copy(), "act": self.act[:n].copy(), "y": self.y[:n].copy(),
                "y_true": self.y_true[:n].copy()}

    def load_state_dict(self, s: dict) -> None:
        self.n = 0
        self.add(s["obs"], s["act"], s["y"], s["y_true"])


@dataclass
class RoundStats:
    epochs: int = 0
    train_acc: float = 0.0  # ensemble accuracy against the given labels, last epoch
    loss: float = 0.0
    selected_frac: float = 0.0  # share of (model, pair) slots trained on
    clean_ratio: float = float("nan")  # share of trained-on targets that agree with the truth
    epoch_clean_ratio: list[float] = field(default_factory=list)

    @property
    def clean_ratio_last_epoch(self) -> float:
        """The last epoch's clean ratio: what the selection settles at once any warm-up is over."""
        return self.epoch_clean_ratio[-1] if self.epoch_clean_ratio else float("nan")


class RewardTrainer:
    def __init__(self, ensemble: RewardEnsemble, cfg: RewardConfig, selection: SelectionConfig,
                 device: torch.device, seed: int = 0):
        self.ensemble = ensemble
        self.cfg = cfg
        self.selection = selection
        self.device = device
        self.selector = make_selector(selection)
        self.opts = [torch.optim.Adam(m.parameters(), lr=cfg.lr) for m in ensemble.members]
        self.rounds = 0
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.epochs_done = 0
        self._cache = np.full((len(ensemble), 0), np.nan, np.float32)  # last P[s1 > s0] per model and pair

    def _autocast(self):
        if self.cfg.bf16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train_round(self, data: PreferenceDataset, epochs: int | None = None,
                    early_stop_acc: float | None = None) -> RoundStats:
        epochs = self.cfg.epochs if epochs is None else epochs
        early = self.cfg.early_stop_acc if early_stop_acc is None else early_stop_acc
        self.rounds += 1
        self.selector.start_round(fresh_models=self.cfg.reinit_each_round)
        if self.cfg.reinit_each_round:
            self._reinitialise()
        self._set_lr(len(data))
        stats = RoundStats()
        for epoch in range(epochs):
            # The selector's warm-up counts epochs over the whole run, not per round: only a
            # model that has not yet learned anything should train on every pair (with fresh
            # models each round, that is every round's first epochs).
            ep = self.train_epoch(data, epoch if self.cfg.reinit_each_round else self.epochs_done)
            self.selector.end_epoch()
            self.epochs_done += 1
            stats.epochs = epoch + 1
            stats.train_acc, stats.loss, stats.selected_frac = ep["acc"], ep["loss"], ep["selected_frac"]
            stats.epoch_clean_ratio.append(ep["clean_ratio"])
            # PEBBLE stops on accuracy against the given labels; RIME on the targets it trained on
            # (selected, flips applied), which a noisy label set can reach.
            if ep["acc_selected" if self.cfg.early_stop_on == "selected" else "acc"] >= early:
                break
        valid = [c for c in stats.epoch_clean_ratio if c == c]
        stats.clean_ratio = float(np.mean(valid)) if valid else float("nan")
        return stats

    def _set_lr(self, labels: int) -> None:
        """reward.lr_warmup_labels: the learning rate ramps linearly with the labels received (RIME
        ramps its reward optimiser over the first third of its feedback budget)."""
        warm = self.cfg.lr_warmup_labels
        lr = self.cfg.lr if not warm else self.cfg.lr * min(1.0, max(labels, 1) / warm)
        for opt in self.opts:
            for group in opt.param_groups:
                group["lr"] = lr

    def _reinitialise(self) -> None:
        """Fresh weights (seeded by run seed, round and member), fresh optimisers, empty peer cache;
        the global torch RNG is left as it was, so the rest of the run is unaffected."""
        cuda = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            for i, m in enumerate(self.ensemble.members):
                torch.manual_seed(self.seed * 1_000_003 + self.rounds * 1000 + i)
                for layer in m.modules():
                    if isinstance(layer, torch.nn.Linear):
                        layer.reset_parameters()
        self.opts = [torch.optim.Adam(m.parameters(), lr=self.cfg.lr) for m in self.ensemble.members]
        self._cache[:] = np.nan

    def train_epoch(self, data: PreferenceDataset, epoch: int) -> dict[str, float]:
        n, bs, k_models = len(data), self.cfg.batch_size, len(self.ensemble)
        if self._cache.shape[1] < n:  # grow the peer-prediction cache with the dataset (NaN = unseen)
            grown = np.full((k_models, max(n, 2 * self._cache.shape[1])), np.nan, np.float32)
            grown[:, : self._cache.shape[1]] = self._cache
            self._cache = grown
        if n == 0:
            return {"acc": 0.0, "acc_selected": 0.0, "loss": 0.0, "selected_frac": 0.0, "clean_ratio": float("nan")}
        perms = [self.rng.permutation(n) for _ in range(k_models)]
        correct = total = 0
        sel_correct = sel_total = 0
        loss_sum = 0.0
        kept = slots = clean = known = 0
        for start in range(0, n, bs):
            for k in range(k_models):
                idx = perms[k][start:start + bs]
                obs = torch.as_tensor(data.obs[idx], device=self.device)
                act = torch.as_tensor(data.act[idx], device=self.device)
                y = torch.as_tensor(data.y[idx], device=self.device)
                needed = self.selector.inputs_for(k, k_models) - {k}
                with self._autocast():
                    own = segment_returns(self.ensemble.members[k], obs, act).float()
                own_p = prob_second_preferred(own.detach())
                self._cache[k, idx] = own_p.cpu().numpy()
                # Row i: model i's P[sigma_1 > sigma_0] on this minibatch. Models the selector does
                # not look at keep model k's values as a placeholder (never read).
                probs = own_p.unsqueeze(0).repeat(k_models, 1)
                for i in needed:
                    cached = self._cache[i, idx]
                    if self.selection.peer_losses == "cached" and not np.isnan(cached).any():
                        probs[i] = torch.as_tensor(cached, device=self.device)
                    else:
                        with torch.no_grad(), self._autocast():
                            probs[i] = prob_second_preferred(
                                segment_returns(self.ensemble.members[i], obs, act).float())
                losses = binary_preference_loss(probs, y)
                fold = torch.as_tensor(idx % k_models, device=self.device)
                sel = self.selector.select(losses, probs, y, epoch, fold)
                mask, target = sel.mask[k], sel.target[k]
                loss_k = preference_loss(own, target)
                loss = (loss_k * mask).sum() / mask.sum().clamp(min=1)
                self.opts[k].zero_grad(set_to_none=True)
                loss.backward()
                self.opts[k].step()

                loss_sum += loss.item() * len(idx)
                decided = y != 0.5
                pred = (own.detach()[:, 1] > own.detach()[:, 0]).float()
                correct += int((pred == y)[decided].sum())
                total += int(decided.sum())
                sel_decided = mask & (target != 0.5)
                sel_correct += int((pred == target)[sel_decided].sum())
                sel_total += int(sel_decided.sum())
                kept += int(mask.sum())
                slots += len(idx)
                yt = data.y_true[idx]
                has = ~np.isnan(yt)
                if has.any():
                    m_np = mask.cpu().numpy() & has
                    clean += int((target.cpu().numpy()[m_np] == yt[m_np]).sum())
                    known += int(m_np.sum())
        return {
            "acc": correct / max(total, 1),
            "acc_selected": sel_correct / max(sel_total, 1),  # against the targets trained on
            "loss": loss_sum / (n * k_models),
            "selected_frac": kept / max(slots, 1),
            "clean_ratio": clean / known if known else float("nan"),
        }

    @torch.no_grad()
    def accuracy(self, obs: np.ndarray, act: np.ndarray, y: np.ndarray) -> float:
        """Ensemble-mean accuracy on pairs with a strict preference (held-out evaluation)."""
        p = self.ensemble.preference_probs(torch.as_tensor(obs, device=self.device),
                                           torch.as_tensor(act, device=self.device)).mean(0).cpu().numpy()
        decided = y != 0.5
        return float(((p > 0.5).astype(np.float32) == y)[decided].mean())

    def state_dict(self) -> dict:
        return {"opts": [o.state_dict() for o in self.opts], "rng": self.rng.bit_generator.state,
                "epochs_done": self.epochs_done, "cache": self._cache.copy(), "rounds": self.rounds,
                "selector": self.selector.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        for o, so in zip(self.opts, s["opts"], strict=True):
            o.load_state_dict(so)
        self.rng.bit_generator.state = s["rng"]
        self.epochs_done = s["epochs_done"]
        self._cache = s["cache"].copy()
        sel = s["selector"]
        self.rounds = s.get("rounds", sel.get("rounds", 0))  # older checkpoints kept it in the selector
        self.selector.load_state_dict(sel)
