"""Soft Actor-Critic with the behaviour-cloning regulariser of TREND (eqs. 6-7).

    L_actor = E_{s~replay}[ alpha * log pi(a|s) - min_i Q_i(s, a) ]  +  lambda_BC * E_{(s,a)~demos} ||mu(s) - a||^2
    L_critic = sum_i E[(Q_i(s,a) - y)^2],  y = r_hat + gamma * not_done * (min_i Q'_i(s', a') - alpha * log pi(a'|s'))
    L_alpha = E[ -log_alpha * (log pi(a|s) + target_entropy) ]

Options beyond the paper (each off by default, each a config key):
    bc.q_normalize   the SAC term divided by E|min_i Q_i| (TD3+BC), so lambda_BC does not depend on r_hat's scale
                     (bc.q_scale="std": by std_batch(min_i Q_i), which does not depend on r_hat's offset either)
    bc.q_filter      the BC term only on demo states where min_i Q_i(s, a_demo) > min_i Q_i(s, mu(s))
                     (Nair et al. 2018): the demo holds the policy only where the critic still rates it higher
    sac.critic_layernorm  LayerNorm after every hidden layer of the critics (RLPD, Ball et al. 2023)
    sac.actor_delay_updates  the critic learns alone for this many updates before the actor (and the
                     temperature) follow it, so the BC-pretrained policy never climbs an untrained Q
    bc.prior_weight  + prior_weight * E_{s~replay} ||pi(s) - pi_BC(s)||^2: the frozen BC-pretrained
                     actor's mean action on the policy's own states (not only the demo's)

The twin critics are one module with batched weights (one matmul per layer for both).
"""

from __future__ import annotations

import contextlib
import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trend_core.config import SACConfig
from trend_core.kernels import MaybeCompiled, adam, use_bf16
from trend_core.native_policy import MODE_MEAN, MODE_RAW, MODE_SAMPLE, NativeForward
from trend_core.nets import EnsembleLayerNorm, EnsembleLinear, mlp


class TwinCritic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int, n: int = 2, layernorm: bool = False):
        super().__init__()
        dims = [obs_dim + act_dim] + [hidden] * layers
        self.n = n
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.norms = nn.ModuleList(EnsembleLayerNorm(n, hidden) for _ in range(layers)) if layernorm else None
        self.out = EnsembleLinear(n, hidden, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(n, B) Q-values."""
        x = torch.cat([obs, act], -1).unsqueeze(0).expand(self.n, -1, -1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = F.relu(x)
        return self.out(x).squeeze(-1)


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian; log-std squashed into [log_std_min, log_std_max]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, layers: int, log_std_min: float,
                 log_std_max: float):
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, hidden, layers)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(obs).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        return mu, log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, log_prob, deterministic action) with the tanh change-of-variables correction."""
        return self.sample_from(*self(obs))

    @staticmethod
    def sample_from(mu: torch.Tensor, log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`sample` from the network's outputs (so one forward pass can serve several terms)."""
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        a = torch.tanh(u)
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return a, log_prob, torch.tanh(mu)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


def bc_loss(mean_action: torch.Tensor, act: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 6: E ||pi(s) - a||^2 with pi(s) the deterministic (mean) action on the demo states;
    summed over action dims. ``weight`` (0/1 per demo row, the Q-filter) zeroes rows; the mean stays
    over the whole demo batch, so the term fades as the policy overtakes the demo (Nair et al. 2018)."""
    per_row = ((mean_action - act) ** 2).sum(-1)
    return (per_row if weight is None else per_row * weight).mean()


def q_filter(critic: TwinCritic, obs: torch.Tensor, act: torch.Tensor, mean_action: torch.Tensor) -> torch.Tensor:
    """1.0 where the critic rates the demo action above the policy's own mean action, else 0.0."""
    with torch.no_grad():
        q_demo = critic(obs, act).min(0).values
        q_pi = critic(obs, mean_action.detach()).min(0).values
        return (q_demo > q_pi).float()


def as_floats(info: dict[str, torch.Tensor | float]) -> dict[str, float]:
    """An update's diagnostics as plain floats: read only when logged, so no update waits on them."""
    return {k: float(v) for k, v in info.items()}


def distance_to(policy: Actor, obs: torch.Tensor, mean_action: torch.Tensor) -> torch.Tensor:
    """E_s ||mu(s) - mu_policy(s)||^2: the prior terms' pull towards ``policy`` (no gradient into it)."""
    with torch.no_grad():
        target = policy.mean_action(obs)
    return ((mean_action - target) ** 2).sum(-1).mean().float()


def critic_target(reward: torch.Tensor, not_done: torch.Tensor, next_q: torch.Tensor,
                  next_log_prob: torch.Tensor, alpha: torch.Tensor | float, discount: float) -> torch.Tensor:
    """Soft Bellman target with clipped double-Q. next_q: (2, B) target-critic values at (s', a')."""
    soft_v = next_q.min(0).values - alpha * next_log_prob
    return reward + discount * not_done * soft_v


class SAC:
    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, device: torch.device,
                 prior_anchor: str = "bc"):
        self.cfg = cfg
        self.device = device
        self.bf16 = use_bf16(cfg.bf16, torch.device(device))
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, cfg.layers, cfg.log_std_min, cfg.log_std_max).to(device)
        ln = cfg.critic_layernorm
        self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden, cfg.layers, layernorm=ln).to(device)
        self.critic_target = TwinCritic(obs_dim, act_dim, cfg.hidden, cfg.layers, layernorm=ln).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), cfg.critic_lr)
        self.alpha_opt = adam([self.log_alpha], cfg.alpha_lr)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.updates = 0
        self.prior: Actor | None = None  # the frozen BC policy (bc.prior_weight), set by snapshot_prior
        # sac.actor_avg_tau: the Polyak-averaged actor, the evaluated policy (synced after BC pretraining)
        self.actor_avg: Actor | None = None
        if cfg.actor_avg_tau > 0:
            self.actor_avg = copy.deepcopy(self.actor).requires_grad_(False)
            self._actor_params = list(self.actor.parameters())
            self._avg_params = list(self.actor_avg.parameters())
        self.prior_anchor = prior_anchor  # bc.prior_anchor: what the prior term pulls towards
        # The two loss graphs, compiled where sac.compile asks and torch can (kernels.MaybeCompiled).
        # Inductor's own RNG would draw different noise from eager's: fallback_random keeps torch's.
        # Dynamic in the batch dimension only (alpha(t) moves rows between the replay and demo parts;
        # fully dynamic kernels, the feature sizes too, ran ~10% slower); each self-test runs on the
        # first update's own batch (its gradients are cleared before the update's backward).
        opts: dict[str, object] = {"fallback_random": True}
        if torch.device(device).type == "cuda":  # replay each loss graph as one CUDA graph: no per-kernel launches
            opts["triton.cudagraphs"] = True  # (what mode="reduce-overhead" sets; not measured here)
        else:  # the graph's launcher in C++, not Python: the same kernels (the same bits), less overhead
            opts["cpp_wrapper"] = True  # a batch-256 update ~1.14x (interleaved, one thread)
        self._critic_loss_fn = MaybeCompiled(self._critic_loss, cfg.compile, None,
                                             "SAC's critic loss", options=opts, dynamic=None,
                                             batch_dynamic=True)
        self._actor_loss_fn = MaybeCompiled(self._actor_loss, cfg.compile, None, "SAC's actor loss",
                                            reduce=lambda out: out["total"], options=opts, dynamic=None,
                                            batch_dynamic=True)

    def snapshot_prior(self) -> None:
        """Freeze a copy of the actor as it is now (after BC pretraining) as the prior policy."""
        self.prior = copy.deepcopy(self.actor).requires_grad_(False)

    def sync_average(self) -> None:
        """Restart the averaged actor at the actor's weights (after BC pretraining)."""
        if self.actor_avg is not None:
            self.actor_avg.load_state_dict(self.actor.state_dict())

    @property
    def anchor(self) -> Actor | None:
        """The policy the prior term pulls towards (bc.prior_anchor), None where there is none."""
        return self.actor_avg if self.prior_anchor == "averaged" else self.prior

    def _frozen_weight(self, weight: float) -> torch.Tensor | None:
        """The frozen BC policy's own pull (bc.frozen_prior_weight) as a tensor, None where it is off
        or already the anchor (so the loss graph carries no term for it)."""
        if weight <= 0 or self.prior is None or self.anchor is self.prior:
            return None
        return torch.tensor(float(weight), device=self.device)

    @property
    def eval_actor(self) -> Actor:
        """The evaluated and deployed policy: the averaged actor where sac.actor_avg_tau keeps one."""
        return self.actor if self.actor_avg is None else self.actor_avg

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def _autocast(self):
        if self.bf16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, noise: np.ndarray | None = None):
        """One action. Deterministic actions are the evaluated policy's; sampled ones explore with the
        online actor, with torch's white noise or the given standard-normal ``noise`` (act_dim,)
        (sac.noise_beta's coloured noise): tanh(mu + sigma * noise)."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        if deterministic:
            a = self.eval_actor.mean_action(o)
        elif noise is None:
            a = self.actor.sample(o)[0]
        else:
            mu, log_std = self.actor(o)
            a = torch.tanh(mu + log_std.exp() * torch.as_tensor(noise, dtype=mu.dtype, device=mu.device))
        return a.squeeze(0).cpu().numpy()

    def _critic_loss(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor, reward: torch.Tensor,
                     not_done: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """L_critic (eq. at the top): both critics against the clipped double-Q soft target."""
        with self._autocast():
            with torch.no_grad():
                next_a, next_logp, _ = self.actor.sample(next_obs)
                next_q = self.critic_target(next_obs, next_a).float()
                target = critic_target(reward, not_done, next_q, next_logp.float(), alpha, self.cfg.discount)
            q = self.critic(obs, act).float()
            return ((q - target.unsqueeze(0)) ** 2).mean(1).sum()

    def _actor_loss(self, actor_obs: torch.Tensor, bc_obs: torch.Tensor | None, bc_act: torch.Tensor | None,
                    alpha: torch.Tensor, lambda_bc: torch.Tensor, prior_weight: torch.Tensor,
                    q_normalize: bool, filter_bc: bool, use_prior: bool,
                    q_scale_std: bool = False, frozen_weight: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """L_actor (+ lambda_BC * BC, + the prior term): the total to backpropagate, its parts, and
        log pi of the sampled actions (the temperature's loss reads it). bc_obs None: no BC term."""
        n_sac = len(actor_obs)
        out: dict[str, torch.Tensor] = {}
        with self._autocast():
            # One actor pass over the SAC rows and the demo rows: both terms read the same weights.
            mu, log_std = self.actor(torch.cat([actor_obs, bc_obs]) if bc_obs is not None else actor_obs)
            a, logp, mean_a = Actor.sample_from(mu[:n_sac], log_std[:n_sac])
            logp = logp.float()
            q_pi = self.critic(actor_obs, a).float().min(0).values
            actor_loss = (alpha * logp - q_pi).mean()
            total = actor_loss
            if q_normalize:
                q = q_pi.detach()
                out["q_scale"] = (q.std() if q_scale_std else q.abs().mean()).clamp(min=1e-3)
                total = actor_loss / out["q_scale"]
            if bc_obs is not None:
                bc_mean = torch.tanh(mu[n_sac:])
                keep = q_filter(self.critic, bc_obs, bc_act, bc_mean) if filter_bc else None
                l_bc = bc_loss(bc_mean, bc_act, keep).float()
                total = total + lambda_bc * l_bc
                out["bc_loss"] = l_bc.detach()
                if keep is not None:
                    out["bc_kept"] = keep.mean()
            if use_prior:
                l_prior = distance_to(self.anchor, actor_obs, mean_a)
                total = total + prior_weight * l_prior
                out["prior_loss"] = l_prior.detach()
            if frozen_weight is not None:  # bc.frozen_prior_weight: the frozen BC policy beside a moving anchor
                l_frozen = distance_to(self.prior, actor_obs, mean_a)
                total = total + frozen_weight * l_frozen
                out["frozen_prior_loss"] = l_frozen.detach()
        out.update(total=total, actor_loss=actor_loss.detach(), logp=logp.detach())
        return out

    def update(self, critic_batch: dict[str, torch.Tensor], actor_obs: torch.Tensor,
               bc_obs: torch.Tensor | None = None, bc_act: torch.Tensor | None = None,
               lambda_bc: float = 0.0, q_normalize: bool = False, filter_bc: bool = False,
               prior_weight: float = 0.0, q_scale: str = "mean_abs",
               frozen_prior_weight: float = 0.0) -> dict[str, torch.Tensor]:
        """One SAC(+BC) step. The critic trains on critic_batch, the actor's SAC term on actor_obs,
        its BC term on (bc_obs, bc_act); q_normalize divides the SAC term by mean |Q| (q_scale "std":
        by Q's spread over the batch; no gradient either way);
        filter_bc keeps the BC term only where Q rates the demo action higher (:func:`q_filter`);
        prior_weight weighs the squared distance to the prior policy's mean action on actor_obs;
        frozen_prior_weight the same distance to the frozen BC policy's where the anchor moves.
        Returns detached tensors (:func:`as_floats` reads them when they are logged)."""
        cfg = self.cfg
        alpha = self.alpha.detach()
        critic_loss = self._critic_loss_fn(critic_batch["obs"], critic_batch["act"], critic_batch["next_obs"],
                                           critic_batch["reward"], critic_batch["not_done"], alpha)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        info: dict[str, torch.Tensor] = {"critic_loss": critic_loss.detach()}

        if self.updates >= cfg.actor_delay_updates and self.updates % cfg.actor_update_every == 0:
            # The actor's loss reaches the critic only through the action: with the critic's weights
            # frozen, backward skips their gradients (a third of the actor phase's matmuls), which
            # the next critic step would discard anyway.
            self.critic.requires_grad_(False)
            use_bc = bc_obs is not None and lambda_bc > 0 and len(bc_obs) > 0
            out = self._actor_loss_fn(actor_obs, bc_obs if use_bc else None, bc_act if use_bc else None, alpha,
                                      torch.tensor(float(lambda_bc), device=self.device),
                                      torch.tensor(float(prior_weight), device=self.device), q_normalize,
                                      filter_bc and use_bc, prior_weight > 0 and self.anchor is not None,
                                      q_scale == "std", self._frozen_weight(frozen_prior_weight))
            self.actor_opt.zero_grad(set_to_none=True)
            out.pop("total").backward()
            self.critic.requires_grad_(True)
            self.actor_opt.step()
            if self.actor_avg is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(self._avg_params, self._actor_params, cfg.actor_avg_tau)
            logp = out.pop("logp")
            alpha_loss = (self.alpha * (-logp - self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            info.update(out, alpha=self.alpha.detach(), entropy=-logp.mean())

        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)
        self.updates += 1
        return info

    def pretrain_bc(self, obs: torch.Tensor, act: torch.Tensor, steps: int, lr: float, batch: int,
                    generator: torch.Generator | None = None, progress=None) -> list[float]:
        """Behaviour-cloning pretraining of the actor's mean action on the demos (replaces PEBBLE's
        unsupervised phase)."""
        opt = adam(self.actor.parameters(), lr)
        losses = []
        for _ in range(steps):
            i = torch.randint(0, len(obs), (min(batch, len(obs)),), generator=generator, device=obs.device)
            loss = bc_loss(self.actor.mean_action(obs[i]), act[i])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if progress is not None:
                progress(1, loss=losses[-1])
        self.sync_average()
        return losses

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "updates": self.updates,
                "prior": None if self.prior is None else self.prior.state_dict(),
                "actor_avg": None if self.actor_avg is None else self.actor_avg.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        self.actor.load_state_dict(s["actor"])
        self.critic.load_state_dict(s["critic"])
        self.critic_target.load_state_dict(s["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        self.actor_opt.load_state_dict(s["actor_opt"])
        self.critic_opt.load_state_dict(s["critic_opt"])
        self.alpha_opt.load_state_dict(s["alpha_opt"])
        self.updates = s["updates"]
        if s.get("prior") is not None:  # (checkpoints from before bc.prior_weight have none)
            self.snapshot_prior()
            self.prior.load_state_dict(s["prior"])
        if self.actor_avg is not None:  # a checkpoint without one (averaging newly on): start at the actor
            self.actor_avg.load_state_dict(s.get("actor_avg") or s["actor"])


class NumpyPolicy:
    """The actor's forward pass in numpy, for rollout processes: one env step needs a 1x39 input
    through a few small matrices, where torch's per-call overhead would cost more than the
    simulator step itself. Same weights, same outputs as :class:`Actor` (a test checks it).
    ``kernel="native"`` computes the same functions through the compiled kernel of
    :mod:`trend_core.native_policy` (the same noise draws; other rounding, so other last bits)."""

    def __init__(self, state_dict: dict, log_std_min: float, log_std_max: float, seed: int = 0,
                 kernel: str = "numpy"):
        keys = sorted({k.rsplit(".", 1)[0] for k in state_dict}, key=lambda k: int(k.split(".")[1]))
        self.layers = [(state_dict[f"{k}.weight"].detach().cpu().numpy().T.astype(np.float32).copy(),
                        state_dict[f"{k}.bias"].detach().cpu().numpy().astype(np.float32).copy()) for k in keys]
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.rng = np.random.default_rng(seed)
        if kernel not in ("numpy", "native"):
            raise ValueError(f"kernel must be 'numpy' or 'native', not {kernel!r}")
        self.kernel = kernel
        self.native = None
        if kernel == "native":
            self.native = NativeForward(self.layers, log_std_min, log_std_max)

    def _forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.native is not None:
            out = self.native(obs, MODE_RAW)
            half = out.shape[-1] // 2
            return out[..., :half], out[..., half:]
        out = self._forward_rows(np.asarray(obs, np.float32)).copy()
        half = out.shape[-1] // 2
        mu, log_std = out[..., :half], out[..., half:]  # slicing: np.split costs ~5 us a call
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (np.tanh(log_std) + 1)
        return mu, log_std

    def _forward_rows(self, x: np.ndarray) -> np.ndarray:
        """One observation (obs_dim,) or a few (k, obs_dim), into buffers kept per row count: no
        allocation per layer (the actor's hot path; a batch is one row per env it steps). Returns
        the last buffer itself: callers copy it or only read it before the next call."""
        if not hasattr(self, "_bufs"):
            self._bufs: dict[tuple[int, ...], list[np.ndarray]] = {}
        lead = x.shape[:-1]
        bufs = self._bufs.get(lead)
        if bufs is None:
            bufs = self._bufs[lead] = [np.empty((*lead, w.shape[1]), np.float32) for w, _ in self.layers]
        for (w, b), buf in zip(self.layers, bufs, strict=True):
            np.dot(x, w, out=buf)
            buf += b
            if buf is not bufs[-1]:
                np.maximum(buf, 0.0, out=buf)
            x = buf
        return x

    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        if self.native is not None:
            return self.native(obs, MODE_MEAN)
        out = self._forward_rows(np.asarray(obs, np.float32))
        return np.tanh(out[..., : out.shape[-1] // 2])

    def sample(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """tanh(mu + exp(log_std) * noise), computed in place in the forward pass's own buffer
        (the same operations in the same order as :meth:`_forward`, so the same bits; every
        temporary on a few-row array costs a microsecond or two of the actor's step). ``noise``:
        standard-normal rows shaped like the actions (sac.noise_beta's coloured noise), else white
        noise from this policy's own generator."""
        if self.native is not None:
            shape = np.shape(obs)[:-1] + (self.native.act_dim,)
            noise = self.rng.standard_normal(shape, dtype=np.float32) if noise is None else noise
            return self.native(obs, MODE_SAMPLE, noise)
        out = self._forward_rows(np.asarray(obs, np.float32))
        half = out.shape[-1] // 2
        mu, std = out[..., :half], out[..., half:]
        np.tanh(std, out=std)
        std += 1
        std *= 0.5 * (self.log_std_max - self.log_std_min)
        std += self.log_std_min
        np.exp(std, out=std)
        noise = (self.rng.standard_normal(mu.shape, dtype=np.float32) if noise is None
                 else np.array(noise, np.float32).reshape(mu.shape))
        noise *= std
        noise += mu
        return np.tanh(noise, out=noise)
