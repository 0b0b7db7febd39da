"""Training the reward ensemble on labelled pairs with a selector (one reward round).

Each model draws its own minibatch order (diversity through sample order, as the paper asks).
For model k's minibatch the selector ranks the pairs with every model's loss on that same
minibatch, so "peer j's small-loss pairs" are always judged on the data model k is about to use.
The K models step together: one batched forward over the K minibatches (model k on its own), the
K selections, one backward of the summed losses and one optimiser step; each model's gradient is
its own loss's, since no parameter is shared. Statistics stay on the device until the epoch ends.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch

from trend_core.config import RewardConfig, SelectionConfig
from trend_core.kernels import MaybeCompiled, adam, use_bf16
from trend_core.reward import (
    RewardEnsemble,
    binary_preference_loss,
    preference_loss,
    prob_second_preferred,
    segment_returns,
)
from trend_core.selection import make_selector


class PreferenceDataset:
    """Growing store of labelled pairs: segments (obs, act), label y, and (if known) the truth.
    Pairs made from the demonstrations (reward.demo_pairs) are marked ``demo``: ``labels`` counts
    only the others, the ones a labeller answered."""

    def __init__(self, obs_dim: int, act_dim: int, seg_len: int, capacity: int = 100_000):
        self.obs = np.zeros((capacity, 2, seg_len, obs_dim), np.float32)
        self.act = np.zeros((capacity, 2, seg_len, act_dim), np.float32)
        self.y = np.zeros(capacity, np.float32)
        self.y_true = np.full(capacity, np.nan, np.float32)  # NaN when the truth is unknown
        self.demo = np.zeros(capacity, bool)
        self.n = 0
        self.n_demo = 0

    def __len__(self) -> int:
        return self.n

    @property
    def capacity(self) -> int:
        return len(self.y)

    @property
    def labels(self) -> int:
        """Pairs a labeller answered (the demo pairs left out)."""
        return self.n - self.n_demo

    def add(self, obs: np.ndarray, act: np.ndarray, y: np.ndarray, y_true: np.ndarray | None = None,
            demo: bool | np.ndarray = False) -> None:
        m = len(y)
        if self.n + m > len(self.y):
            raise OverflowError(f"preference dataset full ({len(self.y)} pairs)")
        sl = slice(self.n, self.n + m)
        self.obs[sl], self.act[sl], self.y[sl], self.demo[sl] = obs, act, y, demo
        if y_true is not None:
            self.y_true[sl] = y_true
        self.n += m
        self.n_demo += int(self.demo[sl].sum())

    def state_dict(self) -> dict:
        n = self.n
        return {"obs": self.obs[:n].copy(), "act": self.act[:n].copy(), "y": self.y[:n].copy(),
                "y_true": self.y_true[:n].copy(), "demo": self.demo[:n].copy()}

    def load_state_dict(self, s: dict) -> None:
        self.n = self.n_demo = 0
        self.add(s["obs"], s["act"], s["y"], s["y_true"], s.get("demo", False))  # older: no demo pairs


class LabelPrefix:
    """The first ``n`` pairs of a PreferenceDataset, fixed: what a round trains on while labels keep
    coming (the dataset only appends, into arrays it never reallocates)."""

    def __init__(self, data: PreferenceDataset):
        self.obs, self.act, self.y, self.y_true, self.n = data.obs, data.act, data.y, data.y_true, data.n
        self.demo, self.labels = data.demo, data.labels

    def __len__(self) -> int:
        return self.n


@dataclass
class RoundStats:
    labels: int = 0  # the labeller's pairs the round trained on (demo pairs left out)
    epochs: int = 0  # all passes, recent_epochs included
    recent_epochs: int = 0  # passes over only the newest labels (reward.recent_labels)
    train_acc: float = 0.0  # ensemble accuracy against the given labels, last epoch
    loss: float = 0.0
    selected_frac: float = 0.0  # share of (model, pair) slots trained on
    # share of (model, pair) slots forwarded with gradients, last epoch: 1 on the default path,
    # about selected_frac under reward.backprop_selected_only (the record that it ran that way)
    grad_frac: float = 1.0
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
        self.bf16 = use_bf16(cfg.bf16, torch.device(device))
        self.selector = make_selector(selection)
        # One Adam over the batched weights: Adam is elementwise, so this is K per-model Adams.
        self.opt = adam(ensemble.parameters(), cfg.lr)
        self._forward_each = MaybeCompiled(ensemble.forward_each, cfg.compile, self._probe_inputs)
        self.selected_only = cfg.backprop_selected_only
        if self.selected_only and self.selector.reads_own_outputs():
            raise ValueError(f"reward.backprop_selected_only needs a selector that picks model k's pairs "
                             f"without model k's own outputs (selection.method = 'tri' without keep_rate_auto); "
                             f"got selection.method = {selection.method!r}"
                             + (" with keep_rate_auto" if selection.keep_rate_auto else ""))
        self.rounds = 0
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.epochs_done = 0
        # Each model's last P[s1 > s0] per pair (on the device), and where it has one (on the host,
        # so checking it costs no device sync).
        self._cache = torch.full((len(ensemble), 0), float("nan"), device=device)
        self._seen = np.zeros((len(ensemble), 0), bool)

    def _autocast(self):
        if self.bf16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train_round(self, data: PreferenceDataset, epochs: int | None = None,
                    early_stop_acc: float | None = None) -> RoundStats:
        return self.run_round(data, self.start_round(len(data)), epochs, early_stop_acc)

    def start_round(self, labels: int) -> bool:
        """A round's opening, on ``labels`` pairs: the round count, fresh models where due (drawn
        from the global torch RNG, so it runs on the caller's thread), the learning rate. Returns
        whether the models are fresh: ``run_round``'s argument."""
        self.rounds += 1
        fresh = self.fresh_round()
        self.selector.start_round(fresh_models=fresh)
        if fresh:
            self._reinitialise()
        self._set_lr(labels)
        return fresh

    def run_round(self, data: PreferenceDataset | LabelPrefix, fresh: bool, epochs: int | None = None,
                  early_stop_acc: float | None = None) -> RoundStats:
        """A round's epochs. Reads ``data`` and writes only this trainer and its ensemble, and draws
        nothing from torch's global RNG: it may run on a thread of its own."""
        epochs = self.round_epochs(len(data), fresh) if epochs is None else epochs
        early = self.cfg.early_stop_acc if early_stop_acc is None else early_stop_acc
        stats = RoundStats(labels=data.labels)
        # reward.recent_labels/epochs: carried models first revisit the newest labels (those from
        # where the policy has just been), then the round's passes over all of them consolidate.
        recent = min(self.cfg.recent_labels, len(data))
        if recent and not fresh and self.epochs_done > 0:
            for _ in range(self.cfg.recent_epochs):
                ep = self._pass(data, self.epochs_done, start=len(data) - recent)
                stats.recent_epochs += 1
                stats.epoch_clean_ratio.append(ep["clean_ratio"])
        for epoch in range(epochs):
            # The selector's warm-up counts epochs over the whole run, not per round: only a
            # model that has not yet learned anything should train on every pair (with fresh
            # models each round, that is every round's first epochs). reward.rewarm_each_round
            # restarts it every round for carried models too.
            ep = self._pass(data, epoch if fresh or self.cfg.rewarm_each_round else self.epochs_done)
            stats.epochs = stats.recent_epochs + epoch + 1
            stats.train_acc, stats.loss, stats.selected_frac = ep["acc"], ep["loss"], ep["selected_frac"]
            stats.grad_frac = ep["grad_frac"]
            stats.epoch_clean_ratio.append(ep["clean_ratio"])
            # PEBBLE stops on accuracy against the given labels; RIME on the targets it trained on
            # (selected, flips applied), which a noisy label set can reach.
            if ep["acc_selected" if self.cfg.early_stop_on == "selected" else "acc"] >= early:
                break
        valid = [c for c in stats.epoch_clean_ratio if c == c]
        stats.clean_ratio = float(np.mean(valid)) if valid else float("nan")
        return stats

    def _pass(self, data: PreferenceDataset | LabelPrefix, epoch: int, start: int = 0) -> dict[str, float]:
        """One counted epoch: train_epoch, then the selector's and the trainer's epoch bookkeeping."""
        ep = self.train_epoch(data, epoch, start)
        self.selector.end_epoch()
        self.epochs_done += 1
        return ep

    def round_epochs(self, labels: int, fresh: bool) -> int:
        """Epochs of a round on ``labels`` pairs: reward.epochs, or for carried models under
        reward.max_round_pairs as many whole passes as fit that many pair visits (at least one).
        Models that have not trained yet (a run's first round) count as fresh."""
        cap = self.cfg.max_round_pairs
        if fresh or self.epochs_done == 0 or not cap or labels == 0:
            return self.cfg.epochs
        return min(self.cfg.epochs, max(1, round(cap / labels)))

    def fresh_round(self) -> bool:
        """Whether this round (``self.rounds``, counted from 1) starts from fresh models: every round
        with reward.reinit_each_round, rounds 1 + N, 1 + 2N, ... with reward.reinit_every = N (the
        first round's models are fresh anyway)."""
        every = 1 if self.cfg.reinit_each_round else self.cfg.reinit_every
        return every > 0 and (every == 1 or (self.rounds > 1 and (self.rounds - 1) % every == 0))

    def _set_lr(self, labels: int) -> None:
        """reward.lr_warmup_labels: the learning rate ramps linearly with the labels received (RIME
        ramps its reward optimiser over the first third of its feedback budget)."""
        warm = self.cfg.lr_warmup_labels
        lr = self.cfg.lr if not warm else self.cfg.lr * min(1.0, max(labels, 1) / warm)
        for group in self.opt.param_groups:
            group["lr"] = lr

    def _reinitialise(self) -> None:
        """Fresh weights (seeded by run seed, round and member), fresh optimisers, empty peer cache;
        the global torch RNG is left as it was, so the rest of the run is unaffected."""
        cuda = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            for i in range(len(self.ensemble)):
                torch.manual_seed(self.seed * 1_000_003 + self.rounds * 1000 + i)
                self.ensemble.init_member(i)
        self.opt = adam(self.ensemble.parameters(), self.cfg.lr)
        self._seen[:] = False

    def _probe_inputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Small stand-in minibatches (K, 4 pairs, 2, 3 steps, dim) for the compiled forward's self-test."""
        k, d_in = len(self.ensemble), self.ensemble.layers[0].weight.shape[1]
        obs_dim = d_in - 1 if self.ensemble.use_action else d_in  # a state reward reads no action
        obs = torch.zeros(k, 4, 2, 3, obs_dim, device=self.device)
        return obs, torch.zeros(k, 4, 2, 3, 1, device=self.device)

    def _grow_cache(self, n: int) -> None:
        """Room in the peer-prediction cache for n pairs (grown with the dataset; unseen = not cached)."""
        k, have = self._cache.shape
        if have >= n:
            return
        size = max(n, 2 * have)
        grown = torch.full((k, size), float("nan"), device=self.device)
        grown[:, :have] = self._cache
        seen = np.zeros((k, size), bool)
        seen[:, :have] = self._seen
        self._cache, self._seen = grown, seen

    def _select_for(self, k: int, data: PreferenceDataset | LabelPrefix, idx: np.ndarray, idx_t: torch.Tensor,
                    obs_k: torch.Tensor | None, act_k: torch.Tensor | None, y: torch.Tensor,
                    own_p: torch.Tensor | None, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Model k's keep-mask and targets on its minibatch idx[k]. Peers' predictions come from the
        cache where every pair has one (selection.peer_losses = "cached"), else from a no-grad forward
        on obs_k/act_k (None: gathered here). own_p: model k's own predictions (None where the
        selector does not read them: reward.backprop_selected_only)."""
        k_models, dev = len(self.ensemble), self.device
        needed = self.selector.inputs_for(k, k_models) - {k}
        # Row i: model i's P[sigma_1 > sigma_0] on model k's minibatch. Models the selector does not
        # look at keep a placeholder (never read): model k's own values, or 1/2 where those come later.
        fill = own_p if own_p is not None else torch.full((len(y),), 0.5, device=dev)
        probs = fill.unsqueeze(0).repeat(k_models, 1)
        for i in needed:
            if self.selection.peer_losses == "cached" and self._seen[i, idx[k]].all():
                probs[i] = self._cache[i, idx_t[k]]
            else:
                if obs_k is None:
                    obs_k = torch.as_tensor(data.obs[idx[k]], device=dev)
                    act_k = torch.as_tensor(data.act[idx[k]], device=dev)
                with torch.no_grad(), self._autocast():
                    probs[i] = prob_second_preferred(
                        segment_returns(self.ensemble.members[i], obs_k, act_k).float())
        losses = binary_preference_loss(probs, y)
        trusted = data.demo[idx[k]]
        if not trusted.any():
            sel = self.selector.select(losses, probs, y, epoch, idx_t[k] % k_models)
            return sel.mask[k], sel.target[k]
        # Demo pairs (reward.demo_pairs) are trusted: always trained on, towards their own label, and
        # outside the selector, whose keep-rate and statistics see only the labeller's pairs.
        judged = torch.as_tensor(~trusted, device=dev)
        mask = torch.as_tensor(trusted, device=dev)
        target = y.clone()
        if not trusted.all():
            sel = self.selector.select(losses[:, judged], probs[:, judged], y[judged], epoch,
                                       (idx_t[k] % k_models)[judged])
            mask[judged], target[judged] = sel.mask[k], sel.target[k]
        return mask, target

    def train_epoch(self, data: PreferenceDataset | LabelPrefix, epoch: int, start: int = 0) -> dict[str, float]:
        """One pass over pairs ``start``..len(data) (indices stay global: the peer cache is per pair)."""
        n, bs, k_models = len(data), self.cfg.batch_size, len(self.ensemble)
        self._grow_cache(n)
        if n - start <= 0:
            return {"acc": 0.0, "acc_selected": 0.0, "loss": 0.0, "selected_frac": 0.0, "grad_frac": 0.0,
                    "clean_ratio": float("nan")}
        # (K, n - start): each model its own order
        perms = np.stack([start + self.rng.permutation(n - start) for _ in range(k_models)])
        # loss, correct, total, sel_correct, sel_total, kept, clean, known: summed over the epoch
        sums = torch.zeros(8, device=self.device)
        slots = grad_slots = 0
        step = self._minibatch_selected if self.selected_only else self._minibatch
        for first in range(0, n - start, bs):
            idx = perms[:, first:first + bs]  # (K, b): model k's minibatch is row k
            total_loss, with_grad = step(data, idx, epoch, sums)
            slots += idx.size
            grad_slots += with_grad
            self.opt.zero_grad(set_to_none=True)
            total_loss.backward()
            self.opt.step()
        loss, correct, total, sel_correct, sel_total, kept, clean, known = sums.tolist()
        return {
            "acc": correct / max(total, 1),
            "acc_selected": sel_correct / max(sel_total, 1),  # against the targets trained on
            "loss": loss / ((n - start) * k_models),
            "selected_frac": kept / max(slots, 1),
            "grad_frac": grad_slots / max(slots, 1),
            "clean_ratio": clean / known if known else float("nan"),
        }

    def _minibatch(self, data: PreferenceDataset | LabelPrefix, idx: np.ndarray, epoch: int,
                   sums: torch.Tensor) -> tuple[torch.Tensor, int]:
        """One step's summed loss: one batched forward with gradients over all K minibatches, then
        the K selections (peers' predictions from the cache this forward has just refreshed). Also
        returns how many (model, pair) slots the forward with gradients covered: all of them."""
        k_models, dev = len(self.ensemble), self.device
        rows = np.arange(k_models)[:, None]
        obs = torch.as_tensor(data.obs[idx], device=dev)
        act = torch.as_tensor(data.act[idx], device=dev)
        y_all = torch.as_tensor(data.y[idx], device=dev)
        y_true = torch.as_tensor(data.y_true[idx], device=dev)  # NaN where the truth is unknown
        idx_t = torch.as_tensor(idx, device=dev)
        with self._autocast():
            own_all = self._forward_each(obs, act).sum(-1).float()  # (K, b, 2) segment returns
        own_p_all = prob_second_preferred(own_all.detach())
        self._cache[torch.as_tensor(rows, device=dev), idx_t] = own_p_all
        self._seen[rows, idx] = True
        total_loss = own_all.new_zeros(())
        for k in range(k_models):
            own, y = own_all[k], y_all[k]
            mask, target = self._select_for(k, data, idx, idx_t, obs[k], act[k], y, own_p_all[k], epoch)
            loss_k = (preference_loss(own, target) * mask).sum() / mask.sum().clamp(min=1)
            total_loss = total_loss + loss_k
            self._tally(sums, own.detach(), y, mask, target, y_true[k], loss_k)
        return total_loss, idx.size

    def _minibatch_selected(self, data: PreferenceDataset | LabelPrefix, idx: np.ndarray, epoch: int,
                            sums: torch.Tensor) -> tuple[torch.Tensor, int]:
        """reward.backprop_selected_only: the K selections first (peers' predictions from the cache as
        their last passes left it), then one batched forward with gradients over only the selected
        pairs and one without over the rest. The unselected pairs add nothing to a model's loss, so
        the gradient is the same one; their no-grad forward still refreshes the cache and the
        statistics. With the paper's keep-rate 0.6 that is ~0.75x the arithmetic of a step. Also returns
        how many (model, pair) slots the forward with gradients covered: K x m."""
        k_models, dev = len(self.ensemble), self.device
        rows = np.arange(k_models)[:, None]
        idx_t = torch.as_tensor(idx, device=dev)
        y_all = torch.as_tensor(data.y[idx], device=dev)
        picks = [self._select_for(k, data, idx, idx_t, None, None, y_all[k], None, epoch) for k in range(k_models)]
        mask = torch.stack([m for m, _ in picks])
        # Each row reordered with its selected pairs first: columns :m hold every model's selected
        # pairs (and, where a model kept fewer than m, a few of its unselected ones, masked out).
        order = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)
        m = max(1, int(mask.sum(1).max()))
        idx_s = idx[rows, order.cpu().numpy()]
        mask = mask.gather(1, order)
        target = torch.stack([t for _, t in picks]).gather(1, order)
        y_all = y_all.gather(1, order)
        y_true = torch.as_tensor(data.y_true[idx_s], device=dev)
        obs = torch.as_tensor(data.obs[idx_s], device=dev)
        act = torch.as_tensor(data.act[idx_s], device=dev)
        with self._autocast():
            own_sel = self._forward_each(obs[:, :m], act[:, :m]).sum(-1).float()  # (K, m, 2)
        own_d = own_sel.detach()
        if m < idx.shape[1]:
            with torch.no_grad(), self._autocast():
                rest = self._forward_each(obs[:, m:], act[:, m:]).sum(-1).float()
            own_d = torch.cat([own_d, rest], dim=1)
        self._cache[torch.as_tensor(rows, device=dev), torch.as_tensor(idx_s, device=dev)] = \
            prob_second_preferred(own_d)
        self._seen[rows, idx_s] = True
        total_loss = own_sel.new_zeros(())
        for k in range(k_models):
            loss_k = ((preference_loss(own_sel[k], target[k, :m]) * mask[k, :m]).sum()
                      / mask[k].sum().clamp(min=1))
            total_loss = total_loss + loss_k
            self._tally(sums, own_d[k], y_all[k], mask[k], target[k], y_true[k], loss_k)
        return total_loss, k_models * m

    @staticmethod
    def _tally(sums: torch.Tensor, own_d: torch.Tensor, y: torch.Tensor, mask: torch.Tensor,
               target: torch.Tensor, y_true: torch.Tensor, loss_k: torch.Tensor) -> None:
        """Adds one model's minibatch to the epoch's sums (on the device: no sync per step)."""
        pred = (own_d[:, 1] > own_d[:, 0]).float()
        decided = y != 0.5
        sel_decided = mask & (target != 0.5)
        known = mask & ~torch.isnan(y_true)
        sums += torch.stack([
            loss_k.detach() * len(y), ((pred == y) & decided).sum(), decided.sum(),
            ((pred == target) & sel_decided).sum(), sel_decided.sum(), mask.sum(),
            ((target == y_true) & known).sum(), known.sum()]).float()

    @torch.no_grad()
    def accuracy(self, obs: np.ndarray, act: np.ndarray, y: np.ndarray) -> float:
        """Ensemble-mean accuracy on pairs with a strict preference (held-out evaluation)."""
        p = self.ensemble.preference_probs(torch.as_tensor(obs, device=self.device),
                                           torch.as_tensor(act, device=self.device)).mean(0).cpu().numpy()
        decided = y != 0.5
        return float(((p > 0.5).astype(np.float32) == y)[decided].mean())

    def state_dict(self) -> dict:
        cache = self._cache.cpu().numpy().copy()
        cache[~self._seen] = np.nan
        return {"opt": self.opt.state_dict(), "rng": self.rng.bit_generator.state,
                "epochs_done": self.epochs_done, "cache": cache, "rounds": self.rounds,
                "selector": self.selector.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        # Checkpoints from before the batched ensemble hold one Adam state per model.
        self.opt.load_state_dict(s["opt"] if "opt" in s else merge_member_adam_states(s["opts"]))
        self.rng.bit_generator.state = s["rng"]
        self.epochs_done = s["epochs_done"]
        cache = np.asarray(s["cache"], np.float32)
        self._seen = ~np.isnan(cache)
        self._cache = torch.as_tensor(cache, device=self.device).clone()
        sel = s["selector"]
        self.rounds = s.get("rounds", sel.get("rounds", 0))  # older checkpoints kept it in the selector
        self.selector.load_state_dict(sel)


def merge_member_adam_states(states: list[dict]) -> dict:
    """K per-model Adam states (RewardModel parameter order: net.0.weight, net.0.bias, ...) as the
    one Adam state of the batched ensemble (layers.j.weight stacked transposed, biases (K, 1, out))."""
    n_params = len(states[0]["param_groups"][0]["params"])
    merged: dict[int, dict] = {}
    for p in range(n_params):
        per = [st["state"][p] for st in states if p in st["state"]]
        if len(per) != len(states):
            continue  # never stepped: Adam starts it fresh
        weight = p % 2 == 0
        stack = (lambda xs: torch.stack([x.T for x in xs])) if weight else (lambda xs: torch.stack(xs).unsqueeze(1))
        step = torch.as_tensor(per[0]["step"], dtype=torch.float32).clone()  # one per parameter
        merged[p] = {"step": step, "exp_avg": stack([x["exp_avg"] for x in per]),
                     "exp_avg_sq": stack([x["exp_avg_sq"] for x in per])}
    group = dict(states[0]["param_groups"][0])
    return {"state": merged, "param_groups": [group]}
