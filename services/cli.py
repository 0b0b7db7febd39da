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

    try:
        n = args.num if args.num is not None else task_spec(args.task).num_demos
    except ValueError as e:
        print(f"trend demos: {e}", file=sys.stderr)
        return 2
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
    # One BLAS thread, before numpy loads OpenBLAS: the actor's policy call is a few rows through
    # 256-wide layers, where a second BLAS thread only spins against the simulator and its peers
    # (as torch, the actor uses one thread). An operator's own setting wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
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

    if args.write_tls_config:
        from services.bus.acl import write_tls_config

        print(f"wrote {write_tls_config(args.write_tls_config)}")
        return 0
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
    from trend_core.evaluation import evaluate_checkpoint
    from trend_core.provenance import provenance

    episodes = args.episodes if args.episodes is not None else (2 if args.video else 50)
    if episodes < 1:
        print(f"trend eval: --episodes must be at least 1 (got {episodes})", file=sys.stderr)
        return 2
    if args.video and len(args.checkpoints) != 1:
        print("trend eval: --video takes one checkpoint", file=sys.stderr)
        return 2
    for ck in args.checkpoints:
        if not Path(ck).is_file():
            print(f"trend eval: no such checkpoint: {ck}", file=sys.stderr)
            return 2
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    here = provenance("cpu")  # what this evaluation ran with (the policy runs on the CPU)
    for ck in args.checkpoints:
        try:
            if args.video:
                from services.video import record_policy_video

                res = record_policy_video(ck, args.video, episodes, args.seed, args.fps, args.size)
                res = {k: v for k, v in res.items() if k != "provenance"}
            else:
                res = evaluate_checkpoint(ck, episodes, args.seed, online=args.online_actor)
        except (KeyError, TypeError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
            print(f"trend eval: {ck} is not a TREND checkpoint ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
        print(json.dumps({**res, "provenance": here, "trained_with": _run_provenance(Path(ck))}), flush=True)
    return 0


def _run_provenance(ckpt: Path) -> dict | None:
    """The provenance the run folder's config.json recorded (<run>/checkpoints/ckpt_*.pt), if any."""
    cfg = ckpt.resolve().parent.parent / "config.json"
    try:
        return json.loads(cfg.read_text()).get("provenance")
    except (OSError, ValueError, AttributeError):
        return None


def cmd_tasks(args: argparse.Namespace) -> int:
    from trend_core import expert_success
    from trend_core.tasks import TASKS

    if args.measure:
        def show(task: str, r: dict) -> None:
            print(f"{task}: {r['successes']}/{r['episodes']}", file=sys.stderr, flush=True)

        measured = expert_success.measure_all(episodes=args.episodes, seed=args.seed, progress=show)
        expert_success.save(measured)
    rates = expert_success.load()
    if args.json:
        print(json.dumps({name: {**spec.__dict__, "expert_success": rates.get(name)} for name, spec in TASKS.items()}))
        return 0
    print("| task | demos | camera | obs / act | expert success | instruction |")
    print("|---|---|---|---|---|---|")
    for name, spec in TASKS.items():
        r = rates.get(name)
        rate = f"{r['successes']}/{r['episodes']}" if r else "not measured"
        print(f"| {name} | {spec.num_demos} | {spec.camera} | {spec.obs_dim} / {spec.act_dim} | {rate} | "
              f"{spec.instruction} |")
    weak = [f"{n} ({rates[n]['success_rate']:.0%})" for n in TASKS
            if n in rates and rates[n]["success_rate"] < expert_success.WEAK]
    print(f"\nexperts below {expert_success.WEAK:.0%} success: {', '.join(weak) if weak else 'none'}")
    return 0


def cmd_labels(args: argparse.Namespace) -> int:
    from services.labeller.dataset import export_labels, import_labels

    if args.labels_command == "export":
        meta = export_labels(args.run, args.out, args.db)
        print(json.dumps({"out": args.out, "sidecar": args.out + ".json", "rows": meta["rows"],
                          "sources": meta["sources"]}))
    else:
        print(json.dumps(import_labels(args.file, args.run_dir, args.db)))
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
                        help="override a config key, e.g. --set selection.method=none (repeatable)")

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
    r.add_argument("--listen", action="append",
                   help="endpoint to listen on (default: bus.listen, else the bus.zenoh_config file's, "
                        "else tcp/0.0.0.0:7447)")
    r.add_argument("--write-tls-config", metavar="PATH",
                   help="write the mutual-TLS router config with per-role access control (generated from the "
                        "wire protocol's keys; docker/zenoh-router-tls.json5) and exit")
    r.set_defaults(func=cmd_router)

    h = sub.add_parser("health", help="exit 0 when this role's liveliness token is on the bus (healthchecks)")
    common(h)
    h.add_argument("--role", choices=["learner", "labeller", "explore", "eval"], help="default: $TREND_ROLE")
    h.add_argument("--timeout", type=float, default=5.0)
    h.set_defaults(func=cmd_health)

    ev = sub.add_parser("eval", help="re-evaluate checkpoints' policies on fresh episodes (one JSON line each)")
    ev.add_argument("checkpoints", nargs="+", help="checkpoint files (runs/<run>/checkpoints/ckpt_*.pt)")
    ev.add_argument("--episodes", type=int, help="episodes (default 50; 2 with --video)")
    ev.add_argument("--seed", type=int, help="eval env seed (default: run seed + 2,000,003, unused by the run)")
    ev.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ev.add_argument("--online-actor", action="store_true",
                    help="evaluate the online actor where the run evaluates an averaged one (sac.actor_avg_tau)")
    ev.add_argument("--video", metavar="OUT.mp4", help="render the episodes to this MP4 (+ OUT.json: success, return)")
    ev.add_argument("--fps", type=int, default=20, help="video frame rate")
    ev.add_argument("--size", type=int, help="video frame size in pixels (default: env.render_width x height)")
    ev.set_defaults(func=cmd_eval)

    ta = sub.add_parser("tasks", help="the task table: every Meta-World v3 task with its expert's measured success")
    ta.add_argument("--measure", action="store_true",
                    help="re-measure the experts and rewrite trend_core/expert_success.json (about a minute)")
    ta.add_argument("--episodes", type=int, default=10, help="episodes per task when measuring")
    ta.add_argument("--seed", type=int, default=0, help="env seed when measuring")
    ta.add_argument("--json", action="store_true", help="the table as JSON")
    ta.set_defaults(func=cmd_tasks)

    pl = sub.add_parser("plot", help="learning curves and clean-label ratio of one or more runs")
    pl.add_argument("runs", nargs="+", help="run folders")
    pl.add_argument("--out", default="plot.png")
    pl.add_argument("--group-by", default="run", help="config key that names a curve (run, selection.method, ...)")
    pl.set_defaults(func=cmd_plot)

    lb = sub.add_parser("labels", help="a run's labels as a Parquet dataset: export, or import into a new run")
    lsub = lb.add_subparsers(dest="labels_command", required=True)
    ex = lsub.add_parser("export", help="every stored query with its labels -> Parquet + a JSON sidecar")
    ex.add_argument("run", help="run folder (its labeller/labels.sqlite3 and config.json)")
    ex.add_argument("--out", required=True, help="output .parquet (the sidecar is OUT.json)")
    ex.add_argument("--db", help="labeller store (default RUN/labeller/labels.sqlite3)")
    im = lsub.add_parser("import", help="seed a new run's labeller store with an exported file")
    im.add_argument("file", help="a .parquet written by trend labels export")
    im.add_argument("--run-dir", required=True, help="the new run's folder")
    im.add_argument("--db", help="labeller store (default RUN_DIR/labeller/labels.sqlite3)")
    lb.set_defaults(func=cmd_labels)

    d = sub.add_parser("demos", help="record expert demonstrations with Meta-World's scripted policy")
    d.add_argument("--task", default="button-press-v3", help="any task of `trend tasks`")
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
