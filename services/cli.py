"""The ``trend`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _config(args: argparse.Namespace):
    from trend_core.config import ConfigError, load_config

    overrides: dict = {}
    for item in args.set or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        from trend_core.config import _parse_env_value

        node = overrides
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = _parse_env_value(raw)
    return load_config(args.config, overrides=overrides)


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
