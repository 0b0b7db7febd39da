"""An actor adopts the newest policy of the learner now running: versions are compared within one
learner incarnation, so neither a restarted learner (rolled back to its checkpoint, counting versions
from there) nor a damaged snapshot with a huge version can pin the actor to old weights."""

from __future__ import annotations

import io

import torch

from services.actor.service import ActorService
from services.bus import trend_pb2 as pb
from services.config import load_service_config
from tests.svc_helpers import write_config
from trend_core.sac import Actor


def _weights(cfg, fill: float) -> bytes:
    sc = cfg.sac
    net = Actor(39, 4, sc.hidden, sc.layers, sc.log_std_min, sc.log_std_max)
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(fill)
    buf = io.BytesIO()
    torch.save(net.state_dict(), buf)
    return buf.getvalue()


def _snapshot(cfg, version: int, incarnation: int, fill: float, eval_fill: float | None = None) -> bytes:
    return pb.PolicySnapshot(run=cfg.run, version=version, env_steps=min(version * 10, 2**64 - 1),
                             weights=_weights(cfg, fill), task=cfg.env.task, incarnation=incarnation,
                             eval_weights=b"" if eval_fill is None else _weights(cfg, eval_fill)).SerializeToString()


def _weight(actor: ActorService) -> float:
    return round(float(actor.np_policy.layers[0][0][0, 0]), 6)


def test_versions_count_within_one_learner_incarnation(tmp_path):
    cfg = load_service_config(write_config(tmp_path / "c.toml"), environ={})
    actor = ActorService(cfg)
    actor._adopt(_snapshot(cfg, 120, incarnation=1, fill=0.1))
    assert (actor.version, _weight(actor)) == (120, 0.1)
    actor._adopt(_snapshot(cfg, 119, incarnation=1, fill=0.2))  # older, same learner: ignored
    assert (actor.version, _weight(actor)) == (120, 0.1)
    # A snapshot from a learner the control stream has not announced is not adopted...
    actor._adopt(_snapshot(cfg, 500, incarnation=7, fill=0.9))
    assert (actor.version, _weight(actor)) == (120, 0.1)
    # ...but once it says the learner restarted (from its checkpoint at version 100), that learner's
    # snapshots replace ours at once, though their versions are lower.
    actor.learner_incarnation = 2  # what a Control message of the new incarnation sets
    actor._adopt(_snapshot(cfg, 101, incarnation=2, fill=0.3))
    assert (actor.version, actor.policy_env_steps, _weight(actor)) == (101, 1010, 0.3)
    actor._adopt(_snapshot(cfg, 102, incarnation=2, fill=0.4))
    assert (actor.version, _weight(actor)) == (102, 0.4)
    assert actor.drops.total == 0


def test_a_huge_version_is_dropped_and_cannot_pin_the_actor(tmp_path):
    cfg = load_service_config(write_config(tmp_path / "c.toml"), environ={})
    actor = ActorService(cfg)
    actor._adopt(_snapshot(cfg, 5, incarnation=1, fill=0.1))
    actor._adopt(_snapshot(cfg, 2**64 - 1, incarnation=1, fill=0.9))
    assert actor.drops.snapshot() == {"policy:out_of_range": 1}
    actor._adopt(_snapshot(cfg, 6, incarnation=1, fill=0.2))
    assert (actor.version, _weight(actor)) == (6, 0.2)


def test_weights_that_are_not_finite_are_dropped(tmp_path):
    cfg = load_service_config(write_config(tmp_path / "c.toml"), environ={})
    actor = ActorService(cfg)
    actor._adopt(_snapshot(cfg, 5, incarnation=1, fill=0.1))
    actor._adopt(_snapshot(cfg, 6, incarnation=1, fill=float("nan")))
    assert actor.drops.snapshot() == {"policy:non_finite": 1}
    assert (actor.version, _weight(actor)) == (5, 0.1)


def test_eval_actors_score_the_evaluated_policy_and_explorers_act_with_the_online_one(tmp_path):
    # A learner with sac.actor_avg_tau sends its averaged actor beside the acting one.
    cfg = load_service_config(write_config(tmp_path / "c.toml"), environ={})
    explorer = ActorService(cfg)
    evaluator = ActorService(cfg.model_copy(update={"actor": cfg.actor.model_copy(update={"role": "eval"})}))
    for actor in (explorer, evaluator):
        actor._adopt(_snapshot(cfg, 3, incarnation=1, fill=0.1, eval_fill=0.2))
    assert (_weight(explorer), _weight(evaluator)) == (0.1, 0.2)
    evaluator._adopt(_snapshot(cfg, 4, incarnation=1, fill=0.3))  # no averaged actor: the one policy
    assert _weight(evaluator) == 0.3
