"""Every hyperparameter as a validated pydantic model, loaded from TOML + environment.

Precedence: defaults < TOML file < ``TREND_<SECTION>__<KEY>`` environment variables.
Defaults are the paper's (section V-A), then PEBBLE's / RIME's where the paper is silent.
A bad value raises :class:`ConfigError` naming the dotted key, before anything starts.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

import tomllib
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EnvConfig(_Section):
    task: str = "button-press-v3"  # any row of the task table (trend_core/tasks.py; `trend tasks`)
    render_width: int = Field(224, ge=16, le=1024)
    render_height: int = Field(224, ge=16, le=1024)
    camera: str | None = None  # None: the task's camera (trend_core/tasks.py)
    episode_length: int = Field(500, ge=2, le=500)  # Meta-World's 500; shorter only for tests

    @field_validator("task")
    @classmethod
    def _known_task(cls, v: str) -> str:
        from trend_core.tasks import TASKS, unknown_task_message

        if v not in TASKS:
            raise ValueError(unknown_task_message(v))
        return v


class DemoConfig(_Section):
    num_demos: int | None = Field(None, ge=0, le=100)  # None: paper's 1 / 2 / 3 per task
    path: str | None = None  # load from here instead of generating with the scripted expert
    seed: int = 10_000  # demo episodes use their own seeds, apart from training episodes


class RewardConfig(_Section):
    """The reward model r_hat (an ensemble, the paper's psi_1..3) and how each round trains it."""

    ensemble_size: int = Field(3, ge=1, le=8)
    hidden: int = Field(256, ge=8)
    layers: int = Field(3, ge=1)
    lr: float = Field(3e-4, gt=0)
    batch_size: int = Field(128, ge=2)  # pairs per minibatch
    epochs: int = Field(10, ge=1)  # PEBBLE's reward_update: epochs per round
    # Beyond the paper (true: PEBBLE's r_hat(s, a)): false makes r_hat a function of the state alone,
    # r_hat(s_t). Meta-World's reward is a function of the state (hand, object, goal); a teacher labels
    # segments by what their states earned, so any dependence of a learned r_hat(s, a) on the action is
    # learned from correlation only, and SAC's actor climbs its action gradient directly (dQ/da holds
    # dr_hat/da at the current step). With r_hat(s) an action is credited only through the states it
    # leads to. The segment return shifts by one step (s_0..s_{H-1} rather than the states reached).
    use_action: bool = True
    early_stop_acc: float = Field(0.97, gt=0, le=1)
    # What the early stop measures: accuracy against the given labels (PEBBLE), or against the
    # targets the selector actually trained on (RIME: selected pairs, flips applied).
    early_stop_on: Literal["labels", "selected"] = "labels"
    # Linear warm-up of the reward learning rate with the labels received (None: off; RIME ramps
    # its optimiser over the first third of the feedback budget).
    lr_warmup_labels: int | None = Field(None, ge=1)
    segment_length: int = Field(50, ge=2, le=500)
    # bf16 autocast for reward training; "auto": where the device computes bf16 in hardware (AMX,
    # AVX-512 BF16, a CUDA GPU), fp32 elsewhere (trend_core/kernels.py use_bf16)
    bf16: bool | Literal["auto"] = False
    # torch.compile the ensemble's training forward pass (trend_core/kernels.py; eager where it
    # cannot compile). Same results up to the last bits; ~0.7x the epoch time on a 2-core CPU.
    compile: bool = True
    # Speed (off: the published runs' bits): select each model's pairs before its forward pass and
    # backpropagate through the selected pairs only; the rest get a forward without gradients (it
    # refreshes the peers' cache). The same gradient for the same selection; the selection reads the
    # peers' cache as their previous steps left it (not refreshed by this step's forward), so the bits
    # differ. ~0.75x a round's arithmetic at keep-rate 0.6. Needs selection.method = "tri" without
    # selection.keep_rate_auto (a selector that does not read model k's outputs to pick its pairs).
    backprop_selected_only: bool = False
    # Beyond the paper: start every round from freshly initialised models (new seeds per round) and
    # train on all labels so far. Models carried across rounds select the pairs that agree with what
    # they already learned; fresh ones (with selection.keep_rate_warmup_epochs) judge each round anew.
    reinit_each_round: bool = False
    # Beyond the paper (0: never): carried models, but fresh ones every N-th round (N = 1 is
    # reinit_each_round). Carried models reject the labels that contradict what they already
    # believe; where the policy has moved to new states that belief can be wrong and stay wrong
    # (a screen's carried models rated a far corner like a press while fresh models trained on the
    # same labels rated it below a miss). A fresh start every N rounds bounds how long it lasts.
    reinit_every: int = Field(0, ge=0)
    # Beyond the paper (off): carried models, but the selector's keep-rate warm-up
    # (selection.keep_rate_warmup_epochs) restarts every round, so each round's first epochs train
    # on (nearly) every label before small-loss selection narrows again: labels that contradict what
    # the models believe get a hearing every round instead of only in the run's first epochs.
    rewarm_each_round: bool = False
    # Beyond the paper (0: off): a cap on a carried round's training, in pair visits per model
    # (epochs x labels). Such a round trains min(epochs, max(1, round(max_round_pairs / labels)))
    # epochs over all labels: models carried across rounds already fit the older labels, and ten
    # epochs over every label each round make a run's reward training grow with rounds squared
    # (a CPU-protocol TREND run took 93 min uncapped, 53 min capped at 5,000, side by side). Fresh models
    # (the first round, reinit_each_round, reinit_every) always train the full reward.epochs.
    max_round_pairs: int = Field(0, ge=0)
    # Beyond the paper (0: off): a carried round first trains recent_epochs extra passes over only
    # the newest recent_labels labels, then its epochs over all of them. Under max_round_pairs a late
    # round visits each label about once, so the labels from where the policy has just gone count no
    # more than those from where it was; with a moving policy the carried models then lag it (a
    # cpu-anchor screen's r_hat-true correlation fell from 0.86 to 0.45 while the policy moved).
    recent_labels: int = Field(0, ge=0)
    recent_epochs: int = Field(0, ge=0)
    # Beyond the paper (0: off): each round also adds this many (demo segment, agent segment) pairs
    # labelled "the demo is preferred", as Ibarz et al. 2018 did with demonstrations in Atari. The agent
    # segment is drawn from the query pool and the demo window starts at the same episode step, so
    # the pair compares the same phase of the task. They are free (no query budget) and trusted, as
    # the paper trusts its demos: always trained on, outside the selector (its keep-rate and statistics
    # see only the labeller's pairs); they count in neither labels_total nor the clean ratio (their
    # agreement with the true returns is logged apart, demo_pairs_true). At eps = 0.4 a teacher label
    # carries (1 - 2 eps)^2 = 4% of a clean label's information; 95% of such pairs agreed with the
    # true returns at 20k steps of a Button-Press run (BC policy, 60% success).
    demo_pairs: int = Field(0, ge=0)
    # Beyond the paper (None: demo_pairs every round): the pairs a round adds move linearly from
    # demo_pairs to demo_pairs_end over demo_pairs_decay_steps env steps. A pair says "the demo
    # beats the agent at this phase", which stops being true as the agent learns the task: in two
    # Button-Press runs the new pairs' agreement with the true returns fell from 0.92-0.99 at 10-30k
    # steps to 0.61-0.69 by 100k, while the pairs already stored keep the agreement they had.
    demo_pairs_end: int | None = Field(None, ge=0)
    demo_pairs_decay_steps: int = Field(100_000, ge=1)

    @model_validator(mode="after")
    def _recent_pair(self) -> RewardConfig:
        if (self.recent_labels > 0) != (self.recent_epochs > 0):
            raise ValueError("reward.recent_labels and reward.recent_epochs go together: set both > 0, or neither")
        return self

    @model_validator(mode="after")
    def _demo_pairs_taper(self) -> RewardConfig:
        if self.demo_pairs_end is not None and self.demo_pairs_end > self.demo_pairs:
            raise ValueError("reward.demo_pairs_end must not exceed reward.demo_pairs (the schedule only tapers)")
        return self


class RimeConfig(_Section):
    """RIME's bound and flip rule (Cheng et al. 2024): tau_lower = -ln(rho) + alpha*rho + beta_t * s_KL."""

    alpha: float = 0.5
    beta_max: float = 3.0  # beta_t decays linearly from beta_max to beta_min over beta_decay_rounds
    beta_min: float = 1.0
    beta_decay_rounds: int = Field(30, ge=1)
    flip_tau: float = Field(1e-3, gt=0, lt=1)  # flip a label when its KL exceeds -ln(flip_tau)


class SelectionConfig(_Section):
    """Which labelled pairs each reward model trains on (tri-teaching, eqs. 3-5, and its baselines)."""

    method: Literal["tri", "self", "none", "rime"] = "tri"
    keep_rate: float = Field(0.6, gt=0, le=1)  # the paper's gamma: share of small-loss pairs kept (tri/self)
    # Options beyond the paper, off by default (bench/denoise.py compares them):
    keep_rate_warmup_epochs: int = Field(0, ge=0)  # ramp the keep-rate from 1 to keep_rate (co-teaching)
    keep_rate_auto: bool = False  # keep-rate = 1 - (noise rate estimated from the peers' disagreement)
    keep_rate_min: float = Field(0.5, gt=0, le=1)  # floor of the estimated keep-rate
    keep_threshold: float | None = Field(None, gt=0, lt=1)  # keep a pair iff its peer gives its label
    # at least this probability (instead of the fixed keep_rate share): hard, close pairs stay in
    holdout: bool = False  # tri: each pair is judged by the one model that never trains on it
    # (pair i belongs to fold i mod K; model k trains on the other folds, selected by their judge)
    agree: bool = False  # tri: keep a pair only if the peer and the third model both rank it small-loss
    flip_confident: float | None = Field(None, gt=0.5, lt=1)  # flip a pair both others reject this surely
    # Peer losses for selection: "cached" reuses each model's prediction from its own last pass over
    # the pair (at most one epoch old; costs nothing), "fresh" runs the peers on every minibatch
    # (one extra forward per model and step, ~1.3x the epoch time).
    peer_losses: Literal["cached", "fresh"] = "cached"
    rime: RimeConfig = RimeConfig()


class QueryConfig(_Section):
    """What the labeller is asked, when and how much (PEBBLE's names in the comments)."""

    interval_steps: int = Field(5000, ge=1)  # env steps between reward rounds (num_interact)
    per_round: int = Field(100, ge=1)  # queries asked a round (reward_batch)
    budget: int = Field(20_000, ge=0)  # queries a run may ask in all (max_feedback)
    sampling: Literal["disagreement", "uniform"] = "disagreement"
    candidate_multiplier: int = Field(10, ge=1)
    pool_episodes: int = Field(100, ge=1)  # segment pool keeps the last N episodes
    first_round_uniform: bool = True


class TeacherConfig(_Section):
    eps: float = Field(0.4, ge=0, le=1)  # flip probability
    # B-Pref knobs: beta=None is the perfectly rational teacher; gamma discounts early steps.
    beta: float | None = Field(None, gt=0)
    gamma: float = Field(1.0, gt=0, le=1)
    skip_threshold: float = Field(0.0, ge=0)  # skip pairs whose both returns are below this
    equal_threshold: float = Field(0.0, ge=0)  # equal label when |R0-R1| below this
    seed: int = 7


class SACConfig(_Section):
    batch_size: int = Field(512, ge=2)
    actor_lr: float = Field(3e-4, gt=0)
    critic_lr: float = Field(3e-4, gt=0)
    alpha_lr: float = Field(1e-4, gt=0)
    init_temperature: float = Field(0.1, gt=0)
    discount: float = Field(0.99, ge=0, lt=1)
    tau: float = Field(0.005, gt=0, le=1)
    target_update_every: int = Field(2, ge=1)
    actor_update_every: int = Field(1, ge=1)
    hidden: int = Field(256, ge=8)
    layers: int = Field(3, ge=1)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    seed_steps: int = Field(1000, ge=0)  # uniform-random actions before the first update
    updates_per_step: float = Field(1.0, gt=0)
    replay_capacity: int = Field(1_000_000, ge=1000)
    bf16: bool | Literal["auto"] = False  # bf16 autocast for SAC updates; "auto" as reward.bf16
    # torch.compile the update's two loss graphs, forward and backward (trend_core/kernels.py; eager
    # where it cannot compile). Same method, the last bits differ from eager: a run repeats bit for
    # bit with the same setting on the same machine. Off in the schema so tests stay eager and quick.
    compile: bool = False
    # What SAC sees: "std" rescales r_hat to unit standard deviation over the replay buffer at each
    # relabel (beyond the paper). A Bradley-Terry model trained on noisy labels learns a small reward
    # scale (std ~0.03 per step at eps = 0.4, ~0.2 at eps = 0), so SAC's entropy bonus outweighs it and
    # the policy turns random; the scale carries no preference information, so it is removed.
    # "none" feeds r_hat as is (PEBBLE).
    reward_normalize: Literal["none", "std"] = "none"
    # Beyond the paper (0: off): SAC trains on mean - beta * std of the reward ensemble's members,
    # each standardised over the replay buffer at the relabel (a Bradley-Terry reward's offset and
    # scale are arbitrary), instead of their mean. Where the policy reaches states its labels never
    # covered, r_hat's models disagree; a pessimistic reward keeps the actor from following one
    # model's error there.
    reward_pessimism: float = Field(0.0, ge=0)
    # Beyond the paper (off): LayerNorm after every hidden layer of both critics (RLPD, Ball et al.
    # 2023), which bounds Q's growth when the critic is trained on few or off-distribution samples.
    critic_layernorm: bool = False
    # Beyond the paper (0: off): critic-only updates first. Right after the seed steps the critic is
    # untrained, and an actor that ascends it leaves the BC-pretrained policy within a few thousand
    # updates (true returns fell from ~420 to ~60 on the learned and the true reward alike).
    actor_delay_updates: int = Field(0, ge=0)
    # Beyond the paper (0: off): a Polyak average of the actor's weights, avg <- avg + tau (actor - avg)
    # after every actor step, started from the BC-pretrained actor. It is the evaluated and deployed
    # policy (the runs' evaluations, checkpoints' re-evaluations, `trend eval`); the online actor
    # still explores. Once a policy has found the task it can lose it again within ~10k updates
    # (the oracle without the BC prior: 100% at 60k, 50% at 80k); the average moves a step only as
    # far as the recent updates agree.
    actor_avg_tau: float = Field(0.0, ge=0, le=1)
    # Beyond the paper (0: SAC's white noise): the colour of the acting policy's exploration noise,
    # power spectrum ~ 1/f^beta over each episode (1: pink, Eberhard et al. 2023; 2: red). Same
    # per-step N(0, 1), correlated over time, so a BC-initialised policy at a small temperature
    # strays from the demo's path instead of jittering around it (trend_core/exploration.py).
    noise_beta: float = Field(0.0, ge=0, le=3)

    @model_validator(mode="after")
    def _log_std_order(self) -> SACConfig:
        if self.log_std_min >= self.log_std_max:
            raise ValueError("log_std_min must be below log_std_max")
        return self


class BCConfig(_Section):
    enabled: bool = True  # False: no demos at all (TREND w/o demos, PEBBLE, RIME)
    pretrain_steps: int = Field(2000, ge=0)
    pretrain_lr: float = Field(1e-3, gt=0)
    pretrain_batch: int = Field(256, ge=1)
    lambda_bc: float = Field(4.0, ge=0)  # regulariser weight; 0 turns the online BC term off
    # The paper's alpha(t): the share of each SAC batch drawn from the demos (the BC term's batch),
    # decaying linearly from demo_share_start to demo_share_end over demo_share_decay_steps env steps.
    demo_share_start: float = Field(0.5, ge=0, lt=1)
    demo_share_end: float = Field(0.25, ge=0, lt=1)
    demo_share_decay_steps: int = Field(50_000, ge=1)
    # Paper is silent on whether demo transitions also train the critic. Default: no, the
    # critic sees only replay data and demos act purely as the actor's BC regulariser.
    expert_in_critic: bool = False
    # Beyond the paper (off): divide the SAC term by the batch's mean |Q| (TD3+BC's normalisation),
    # so lambda_bc weighs the BC term against a unit-scale RL term whatever r_hat's scale is.
    q_normalize: bool = False
    # Beyond the paper: what q_normalize divides by. "mean_abs" is TD3+BC's E|Q|; but a preference
    # reward's offset is arbitrary (Bradley-Terry sees only differences), and E|Q| grows with it, so
    # the BC/SAC balance would hang on an offset no label fixes (E|Q| ~ 25-35 for TREND's r-hat
    # against ~75 for the true reward at the same point of a run). "std", Q's spread over the batch's
    # states, is offset-free.
    q_scale: Literal["mean_abs", "std"] = "mean_abs"
    # Beyond the paper (off): Q-filtered BC (Nair et al. 2018). The BC term counts only demo states
    # where the critic rates the demo action above the policy's mean action, so the demo holds the
    # policy while the learned reward cannot yet justify leaving it, and lets go where it can.
    q_filter: bool = False
    # Beyond the paper: lambda_BC moves linearly from lambda_bc to lambda_bc_end over
    # lambda_decay_steps env steps (None: constant lambda_bc, the paper's).
    lambda_bc_end: float | None = Field(None, ge=0)
    lambda_decay_steps: int = Field(100_000, ge=1)
    # Beyond the paper (0: off): prior_weight * E_{s~replay} ||mu(s) - mu_BC(s)||^2, with mu_BC the
    # BC-pretrained actor, frozen. The demo term holds the policy only on the demo's own states (with
    # one demo its loss stays ~0.002 while true returns fall from ~280 to ~50 on the policy's own
    # states); this term holds the BC policy's behaviour where the policy actually goes, until the
    # critic has data to justify leaving it. Linear to prior_weight_end over prior_decay_steps.
    prior_weight: float = Field(0.0, ge=0)
    prior_weight_end: float | None = Field(None, ge=0)
    prior_decay_steps: int = Field(100_000, ge=1)
    # Beyond the paper (None: never): from env step prior_release_at the prior's weight, whatever the
    # schedule above gives there, moves linearly to prior_release_to over prior_release_steps. A floor (prior_weight_end
    # > 0) keeps a learned reward from being exploited while it is still poor but caps the ceiling too;
    # a late release keeps the first and lifts the second.
    prior_release_at: int | None = Field(None, ge=0)
    prior_release_steps: int = Field(20_000, ge=1)
    prior_release_to: float = Field(0.0, ge=0)  # the weight the release ends at
    # Beyond the paper: what the prior term pulls the policy towards. "bc": the frozen BC-pretrained
    # policy, so a floor caps how far the policy may ever move (the oracle at ~81% under a 0.1 floor).
    # "averaged": sac.actor_avg_tau's averaged actor, which starts at the BC policy and follows the
    # policy slowly, so the term limits how fast the policy moves (slower than r_hat's next labels can
    # correct it) instead of where it may go.
    prior_anchor: Literal["bc", "averaged"] = "bc"
    # Beyond the paper (0: off): with prior_anchor = "averaged", a second, constant pull of this weight
    # towards the frozen BC policy. The moving anchor follows a policy that a transiently wrong r_hat
    # leads away, so nothing stops it below the BC policy it started from; a small fixed pull keeps a
    # floor under that without the full floor's cap on the ceiling.
    frozen_prior_weight: float = Field(0.0, ge=0)


class TrainConfig(_Section):
    seed: int = 0
    total_steps: int = Field(100_000, ge=1)
    eval_every: int = Field(10_000, ge=1)
    eval_episodes: int = Field(10, ge=1)
    checkpoint_every: int = Field(10_000, ge=1)
    log_every: int = Field(1000, ge=1)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    torch_threads: int = Field(0, ge=0)  # 0: leave torch's default
    online: bool = True  # False: BC pretraining only (the paper's "BC" baseline)
    # True: SAC trains on the simulator's own reward and no preference is ever asked - the ceiling
    # any labeller's learned reward could reach on the same budget (a benchmark reference, not TREND).
    oracle_reward: bool = False
    seed_actions: Literal["auto", "random", "policy"] = "auto"  # auto: BC policy if demos, else random
    checkpoint_keep: int = Field(2, ge=1)
    # Metrics sinks beside metrics.jsonl and eval.csv (always written): modules of trend_core/sinks/
    # (or dotted module paths). "wandb" needs the wandb extra.
    sinks: list[str] = Field(default_factory=lambda: ["tensorboard"])
    wandb_project: str = "trend"
    # One clip of the first evaluation episode per evaluation, to the sinks that show video
    # (TensorBoard: an animated image), rendered with the task's camera at this size (`trend train`).
    eval_video: bool = False
    eval_video_size: int = Field(128, ge=16, le=512)
    eval_video_fps: int = Field(20, ge=1, le=80)

    @field_validator("sinks")
    @classmethod
    def _known_sinks(cls, v: list[str]) -> list[str]:
        from trend_core.sinks import check_sink_name

        return [check_sink_name(n) for n in v]


class TrendConfig(_Section):
    run: str = Field("default", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    env: EnvConfig = EnvConfig()
    demos: DemoConfig = DemoConfig()
    reward: RewardConfig = RewardConfig()
    selection: SelectionConfig = SelectionConfig()
    query: QueryConfig = QueryConfig()
    teacher: TeacherConfig = TeacherConfig()
    sac: SACConfig = SACConfig()
    bc: BCConfig = BCConfig()
    train: TrainConfig = TrainConfig()

    @model_validator(mode="after")
    def _anchor_needs_average(self) -> TrendConfig:
        if self.bc.prior_anchor == "averaged" and self.sac.actor_avg_tau == 0:
            raise ValueError("bc.prior_anchor = 'averaged' needs sac.actor_avg_tau > 0 (the averaged actor)")
        if self.bc.frozen_prior_weight > 0 and self.bc.prior_anchor != "averaged":
            raise ValueError("bc.frozen_prior_weight > 0 needs bc.prior_anchor = 'averaged' (with the 'bc' "
                             "anchor the prior term already pulls towards the frozen BC policy)")
        return self

    @model_validator(mode="after")
    def _selected_only_needs_tri(self) -> TrendConfig:
        from trend_core.selection import make_selector  # (imports this module: not at the top)

        # the selector says whether it reads model k's own outputs (the rule lives there, once)
        if self.reward.backprop_selected_only and make_selector(self.selection).reads_own_outputs():
            raise ValueError("reward.backprop_selected_only needs selection.method = 'tri' without "
                             "selection.keep_rate_auto (the selection must not read model k's own outputs)")
        return self

    @model_validator(mode="after")
    def _demo_pairs_need_demos(self) -> TrendConfig:
        if self.reward.demo_pairs > 0 and self.num_demos == 0:
            raise ValueError("reward.demo_pairs > 0 needs demonstrations (bc.enabled and demos.num_demos > 0)")
        return self

    @property
    def num_demos(self) -> int:
        from trend_core.envs import task_spec

        if not self.bc.enabled:
            return 0
        return task_spec(self.env.task).num_demos if self.demos.num_demos is None else self.demos.num_demos


ENV_PREFIX = "TREND_"

# Keys that moved (old dotted name -> new). A config file, environment variable or --set that uses
# an old name is an error naming the new one; a stored resolved config (a run folder's config.json, a
# checkpoint's, a bench record's) is moved to the new names, so finished runs stay readable.
RENAMED: dict[str, str] = {
    "reward.num_interact": "query.interval_steps",
    "reward.reward_batch": "query.per_round",
    "reward.max_feedback": "query.budget",
    "reward.selector": "selection.method",
    "reward.gamma": "selection.keep_rate",
    "reward.warmup_epochs": "selection.keep_rate_warmup_epochs",
    "reward.gamma_auto": "selection.keep_rate_auto",
    "reward.gamma_min": "selection.keep_rate_min",
    "reward.keep_threshold": "selection.keep_threshold",
    "reward.holdout": "selection.holdout",
    "reward.agree": "selection.agree",
    "reward.flip_confident": "selection.flip_confident",
    "reward.peer_losses": "selection.peer_losses",
    "reward.rime_alpha": "selection.rime.alpha",
    "reward.rime_beta_max": "selection.rime.beta_max",
    "reward.rime_beta_min": "selection.rime.beta_min",
    "reward.rime_beta_decay_rounds": "selection.rime.beta_decay_rounds",
    "reward.rime_flip_tau": "selection.rime.flip_tau",
    "reward.normalize": "sac.reward_normalize",
    "bc.alpha_start": "bc.demo_share_start",
    "bc.alpha_end": "bc.demo_share_end",
    "bc.alpha_decay_steps": "bc.demo_share_decay_steps",
}


def _pop_path(tree: dict[str, Any], dotted: str) -> tuple[bool, Any]:
    *parents, leaf = dotted.split(".")
    node = tree
    for part in parents:
        node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            return False, None
    return (True, node.pop(leaf)) if leaf in node else (False, None)


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for part in parents:
        node = node.setdefault(part, {})
    node.setdefault(leaf, value)  # a new-name value already there wins over the old one


def renamed_keys(tree: dict[str, Any]) -> list[str]:
    """The old key names (RENAMED) that ``tree`` still uses."""
    found = []
    for old in RENAMED:
        node: Any = tree
        for part in old.split("."):
            node = node.get(part, KeyError) if isinstance(node, dict) else KeyError
        if node is not KeyError:
            found.append(old)
    return found


def check_renamed(tree: dict[str, Any], source: str) -> None:
    """Raise :class:`ConfigError` naming the new name of every old key in ``tree``."""
    old = renamed_keys(tree)
    if old:
        lines = [f"config key '{k}' was renamed '{RENAMED[k]}'" for k in old]
        raise ConfigError(f"renamed configuration keys ({source}):\n  " + "\n  ".join(lines))


def migrate_stored(doc: dict[str, Any]) -> dict[str, Any]:
    """A stored resolved config with its keys moved to today's names (a deep copy; unknown keys stay)."""
    out = json.loads(json.dumps(doc))
    for old, new in RENAMED.items():
        present, value = _pop_path(out, old)
        if present:
            _set_path(out, new, value)
    return out


def _parse_env_value(raw: str) -> Any:
    """Interpret an override as a TOML value (numbers, booleans, arrays), else as a string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``--set`` items ("section.key=VALUE", VALUE read as TOML, else a string) as a nested dict."""
    tree: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = _parse_env_value(raw)
    return tree


def is_override_var(name: str) -> bool:
    """An environment variable that overrides a config key (``TREND_SECTION__KEY``, ``TREND_RUN``)."""
    key = name[len(ENV_PREFIX):] if name.startswith(ENV_PREFIX) else ""
    return "__" in key or key == "RUN"


def _env_overrides(environ: dict[str, str]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, raw in environ.items():
        if not is_override_var(name):
            continue
        key = name[len(ENV_PREFIX):]
        path = [p.lower() for p in key.split("__")]
        node = tree
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"environment variable {name} conflicts with another override")
        node[path[-1]] = _parse_env_value(raw)
    return tree


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def format_validation_error(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"config key '{key}': {e['msg']} (got {e.get('input')!r})")
    return f"invalid configuration ({source}):\n  " + "\n  ".join(lines)


def load_config(
    path: str | Path | None = None,
    environ: dict[str, str] | None = None,
    overrides: dict[str, Any] | None = None,
    model: type[TrendConfig] = TrendConfig,
) -> TrendConfig:
    """Load TOML at ``path`` (optional), apply env overrides and explicit ``overrides``.

    A ``.json`` path is a resolved config written by :func:`write_resolved_config` (what `trend up`
    hands its children). ``model`` lets the services validate their own sections (a subclass of
    TrendConfig) from the same file."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text()
            data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
            raise ConfigError(f"config file {p} is not valid {p.suffix[1:].upper() or 'TOML'}: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a table of sections")
        data.pop("provenance", None)  # a run folder's config.json: what produced it, not a setting
        source = str(p)
        # A .json file is a resolved config some version of TREND wrote: moved to today's names. A
        # TOML file is a person's: an old name there is an error that says the new one.
        if p.suffix == ".json":
            data = migrate_stored(data)
        else:
            check_renamed(data, source)
    env = _env_overrides(dict(os.environ if environ is None else environ))
    if env:
        check_renamed(env, "environment: TREND_<SECTION>__<KEY>, e.g. TREND_QUERY__BUDGET")
        source += " + environment"
    data = _merge(data, env)
    if overrides:
        check_renamed(overrides, "--set")
        data = _merge(data, overrides)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, source)) from None


def write_resolved_config(cfg: TrendConfig, path: str | Path) -> Path:
    """Write a fully resolved config (file + environment + ``--set`` applied) as JSON that
    :func:`load_config` reads back to an equal config: what every child of `trend up` loads, and
    each process's record of the settings it actually ran with."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
    os.replace(tmp, p)  # a child starting now never reads half a file
    return p
