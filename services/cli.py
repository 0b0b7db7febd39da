"""The ``trend`` command line."""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
from pathlib import Path


def _config(args: argparse.Namespace):
    from services.config import load_service_config
    from trend_core.config import parse_overrides

    overrides = parse_overrides(args.set or [])
    return load_service_config(args.config or os.environ.get("TREND_CONFIG") or None, overrides=overrides)


def cmd_train(args: argparse.Namespace) -> int:
    from trend_core.driver import Trainer

    cfg = _config(args)
    if args.steps is not None:
        cfg.train.total_steps = args.steps
    run_dir = Path(args.run_dir or f"runs/{cfg.run}")
    trainer = Trainer(cfg, run_dir, progress=not args.no_progress)
    try:
        summary = trainer.train(resume=not args.fresh)
    except KeyboardInterrupt:
        path = trainer.checkpoint()
        print(f"\ninterrupted: checkpoint written to {path}", file=sys.stderr)
        return 130
    finally:
        trainer.close()
    print(json.dumps(summary))
    return 0


def cmd_demos(args: argparse.Namespace) -> int:
    from trend_core.demos import collect_demos
    from trend_core.envs import task_spec

    n = args.num if args.num is not None else task_spec(args.task).num_demos
    demos = collect_demos(args.task, n, args.seed)
    demos.save(args.out)
    print(json.dumps({"task": args.task, "demos": len(demos), "path": args.out,
                      "steps": [len(a) for a in demos.actions]}))
    return 0


def _run_dir(args: argparse.Namespace, cfg) -> Path:
    return Path(args.run_dir or f"runs/{cfg.run}")


def _record_effective(cfg, run_dir: Path, name: str) -> None:
    """Each process writes the config it actually runs with to <run>/config/<name>.json."""
    from trend_core.config import write_resolved_config

    write_resolved_config(cfg, run_dir / "config" / f"{name}.json")


def cmd_learner(args: argparse.Namespace) -> int:
    from services.learner.service import LearnerService

    cfg = _config(args)
    _record_effective(cfg, _run_dir(args, cfg), "learner")
    status = LearnerService(cfg, _run_dir(args, cfg), total_steps=args.steps).serve()
    print(json.dumps({k: status.get(k) for k in ("env_steps", "updates", "labels", "done", "checkpoint")}))
    return 0


def cmd_actor(args: argparse.Namespace) -> int:
    from services.actor.service import ActorService
    from services.config import resolve_actor_id

    cfg = _config(args)
    _record_effective(cfg, _run_dir(args, cfg), resolve_actor_id(cfg.actor.id))
    ActorService(cfg).serve(max_episodes=args.episodes)
    return 0


def cmd_labeller(args: argparse.Namespace) -> int:
    from services.labeller.service import LabellerService

    cfg = _config(args)
    _record_effective(cfg, _run_dir(args, cfg), "labeller")
    LabellerService(cfg, _run_dir(args, cfg)).serve()
    return 0


def cmd_health(args: argparse.Namespace) -> int:
    from services.health import check

    cfg = _config(args)
    ok, msg = check(cfg, args.role or os.environ.get("TREND_ROLE", "learner"), args.timeout)
    print(msg)
    return 0 if ok else 1


def cmd_router(args: argparse.Namespace) -> int:
    from services.router import serve_router

    cfg = _config(args)
    return serve_router(cfg.bus, args.listen)


def cmd_up(args: argparse.Namespace) -> int:
    from services.launcher import Launcher

    cfg = _config(args)  # validate once here so a bad key stops everything before any process starts
    run_dir = _run_dir(args, cfg)
    if args.fresh and run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    # The launcher resolves file + environment + --set once and every child loads that result.
    launcher = Launcher(args.config or os.environ.get("TREND_CONFIG") or None, run_dir, args.actors, args.steps,
                        overrides=args.set or [])
    return launcher.run(display=not args.no_progress)


def cmd_eval(args: argparse.Namespace) -> int:
    from trend_core.driver import evaluate_checkpoint

    if args.episodes < 1:
        print(f"trend eval: --episodes must be at least 1 (got {args.episodes})", file=sys.stderr)
        return 2
    for ck in args.checkpoints:
        if not Path(ck).is_file():
            print(f"trend eval: no such checkpoint: {ck}", file=sys.stderr)
            return 2
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    for ck in args.checkpoints:
        try:
            res = evaluate_checkpoint(ck, args.episodes, args.seed)
        except (KeyError, TypeError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
            print(f"trend eval: {ck} is not a TREND checkpoint ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
        print(json.dumps(res), flush=True)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from services.plot import plot_runs

    out = plot_runs([Path(r) for r in args.runs], Path(args.out), group_by=args.group_by)
    print(json.dumps(out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trend", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--config", "-c", help="TOML config file (configs/*.toml)")
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config key, e.g. --set reward.selector=none (repeatable)")

    t = sub.add_parser("train", help="in-process reference loop: env + scripted teacher + learner")
    common(t)
    t.add_argument("--run-dir", help="run folder (default runs/<run>)")
    t.add_argument("--steps", type=int, help="total env steps (overrides train.total_steps)")
    t.add_argument("--fresh", action="store_true", help="ignore checkpoints in the run folder")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    up = sub.add_parser("up", help="the embedded default: learner, labeller and actors as local processes")
    common(up)
    up.add_argument("--run-dir", help="run folder (default runs/<run>)")
    up.add_argument("--actors", type=int, default=2, help="explore actors (one eval actor is added)")
    up.add_argument("--steps", type=int, help="total env steps (overrides train.total_steps)")
    up.add_argument("--fresh", action="store_true", help="delete the run folder first")
    up.add_argument("--no-progress", action="store_true", help="no live status line")
    up.set_defaults(func=cmd_up)

    for name, func, helptext in (("learner", cmd_learner, "the learner service"),
                                 ("actor", cmd_actor, "one actor (role and id from config/env)"),
                                 ("labeller", cmd_labeller, "the labeller service")):
        sp = sub.add_parser(name, help=helptext)
        common(sp)
        sp.add_argument("--run-dir", help="run folder (default runs/<run>)")
        if name == "learner":
            sp.add_argument("--steps", type=int, help="total env steps")
        if name == "actor":
            sp.add_argument("--episodes", type=int, help="stop after this many episodes")
        sp.set_defaults(func=func)

    r = sub.add_parser("router", help="a Zenoh router (for compose and multi-host deployments)")
    common(r)
    r.add_argument("--listen", action="append", help="endpoint to listen on (default tcp/0.0.0.0:7447)")
    r.set_defaults(func=cmd_router)

    h = sub.add_parser("health", help="exit 0 when this role's liveliness token is on the bus (healthchecks)")
    common(h)
    h.add_argument("--role", choices=["learner", "labeller", "explore", "eval"], help="default: $TREND_ROLE")
    h.add_argument("--timeout", type=float, default=5.0)
    h.set_defaults(func=cmd_health)

    ev = sub.add_parser("eval", help="re-evaluate checkpoints' policies on fresh episodes (one JSON line each)")
    ev.add_argument("checkpoints", nargs="+", help="checkpoint files (runs/<run>/checkpoints/ckpt_*.pt)")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, help="eval env seed (default: run seed + 2,000,003, unused by the run)")
    ev.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ev.set_defaults(func=cmd_eval)

    pl = sub.add_parser("plot", help="learning curves and clean-label ratio of one or more runs")
    pl.add_argument("runs", nargs="+", help="run folders")
    pl.add_argument("--out", default="plot.png")
    pl.add_argument("--group-by", default="run", help="config key that names a curve (run, reward.selector, ...)")
    pl.set_defaults(func=cmd_plot)

    d = sub.add_parser("demos", help="record expert demonstrations with Meta-World's scripted policy")
    d.add_argument("--task", default="button-press-v3")
    d.add_argument("--num", type=int, help="number of demos (default: the paper's per-task count)")
    d.add_argument("--seed", type=int, default=10_000)
    d.add_argument("--out", required=True, help="output .npz path")
    d.set_defaults(func=cmd_demos)
    return p


def main(argv: list[str] | None = None) -> int:
    from trend_core.config import ConfigError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"trend: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
