"""``trend up``: every service as a local OS process on loopback (the embedded default).

The learner listens on a free loopback port in Zenoh peer mode; labeller and actors connect to
it (and find each other through Zenoh's gossip). No router, no Docker.

The launcher resolves the config once (file, then ``TREND_*`` environment, then ``--set``) and
writes it to ``<run>/config.resolved.json``; every child loads that file, with the user's
``TREND_*`` variables taken out of its environment (already applied, and re-applying them would
undo a ``--set`` of the same key) and only its own launch settings (endpoints, actor id and role)
passed as ``--set``.

Children run in their own process groups: Ctrl-C here stops them in order (actors, then labeller,
learner last so its final checkpoint holds everything), and nothing is left behind.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from services.config import load_service_config
from trend_core.config import is_override_var, parse_overrides, write_resolved_config


def _die_with_parent() -> None:
    """In the child: get SIGTERM if the launcher dies (even by SIGKILL), so no process is orphaned."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path


RESOLVED_CONFIG = "config.resolved.json"


def _is_config_var(name: str) -> bool:
    """Config overrides (already in the resolved file) and the config file's own variable."""
    return is_override_var(name) or name == "TREND_CONFIG"


class Launcher:
    def __init__(self, config: str | None, run_dir: Path, actors: int, steps: int | None, port: int | None = None,
                 extra_env: dict[str, str] | None = None, python: str = sys.executable,
                 overrides: list[str] | None = None):
        """``extra_env`` is the environment on top of this process's (TREND_* keys are config
        overrides like any other); ``overrides`` are ``--set`` items. A bad value raises
        ConfigError here, before any process starts."""
        self.run_dir, self.n_actors, self.steps = Path(run_dir), actors, steps
        self.port = port or free_port()
        self.extra_env = extra_env or {}
        self.python = python
        self.children: list[Child] = []
        environ = {**os.environ, **self.extra_env}
        self.cfg = load_service_config(config, environ=environ, overrides=parse_overrides(overrides or []))
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.config = str(write_resolved_config(self.cfg, self.run_dir / RESOLVED_CONFIG))

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _base_args(self, command: str, **launch: object) -> list[str]:
        """The child's command line: the resolved config, then its launch settings as --set."""
        args = [self.python, "-m", "services.cli", command, "--run-dir", str(self.run_dir), "--config", self.config]
        for key, value in launch.items():
            args += ["--set", f"{key.replace('__', '.')}={json.dumps(value)}"]
        return args

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in {**os.environ, **self.extra_env}.items() if not _is_config_var(k)}
        env.setdefault("MUJOCO_GL", "egl")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def spawn(self, name: str, args: list[str], env: dict[str, str]) -> Child:
        log = self.run_dir / "logs" / f"{name}.log"
        with open(log, "ab") as f:
            proc = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                    cwd=Path(__file__).resolve().parents[1], preexec_fn=_die_with_parent)
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def start_learner(self) -> Child:
        args = self._base_args("learner", bus__listen=[self.endpoint])
        if self.steps is not None:
            args += ["--steps", str(self.steps)]
        return self.spawn("learner", args, self._env())

    def start_labeller(self) -> Child:
        return self.spawn("labeller", self._base_args("labeller", bus__connect=[self.endpoint]), self._env())

    def start_actor(self, i: int, role: str = "explore") -> Child:
        ident = f"actor-{i}" if role == "explore" else "eval-0"
        args = self._base_args("actor", bus__connect=[self.endpoint], actor__id=ident, actor__role=role,
                               actor__seed_offset=i + 1)
        return self.spawn(ident, args, self._env())

    def start_all(self) -> None:
        self.start_learner()
        self.start_labeller()
        for i in range(self.n_actors):
            self.start_actor(i)
        self.start_actor(0, role="eval")

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    def status(self) -> dict | None:
        try:
            return json.loads((self.run_dir / "status.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def stop(self, timeout: float = 30.0) -> None:
        """Actors first, then labeller, learner last (it writes the final checkpoint)."""
        order = sorted(self.children, key=lambda c: {"labeller": 1, "learner": 2}.get(c.name, 0))
        for group in ([c for c in order if c.name not in ("labeller", "learner")],
                      [c for c in order if c.name == "labeller"], [c for c in order if c.name == "learner"]):
            for c in group:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.time() + timeout
            for c in group:
                try:
                    c.proc.wait(max(0.1, deadline - time.time()))
                except subprocess.TimeoutExpired:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                    c.proc.wait()

    def run(self, display: bool = True, max_wall_s: float | None = None) -> int:
        """Start everything, show one live status line, stop when the learner is done, on Ctrl-C, or
        after ``max_wall_s`` (then the return code is 124)."""
        signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
        self.start_all()
        learner = self.child("learner")
        tty = sys.stdout.isatty()
        last_print = 0.0
        rc = 0
        try:
            started = time.time()
            while learner.proc.poll() is None:
                time.sleep(0.5)
                if max_wall_s is not None and time.time() - started > max_wall_s:
                    print(f"\ntrend up: still running after {max_wall_s:.0f}s; stopping", file=sys.stderr)
                    rc = 124
                    break
                dead = [c.name for c in self.children if c.proc.poll() not in (None, 0)]
                if dead:
                    print(f"\ntrend up: {', '.join(dead)} exited with an error; logs in {self.run_dir / 'logs'}",
                          file=sys.stderr)
                    rc = 1
                    break
                st = self.status()
                if display and st and (tty or time.time() - last_print > 10):
                    line = format_status(st, self.steps)
                    print(("\r" + line.ljust(110)) if tty else line, end="" if tty else "\n", flush=True)
                    last_print = time.time()
            else:
                rc = learner.proc.returncode
        except KeyboardInterrupt:
            print("\ntrend up: stopping (final checkpoint)...", file=sys.stderr)
            rc = 130
        finally:
            self.stop()
        st = self.status()
        if display and st:
            print(("\n" if tty else "") + format_status(st, self.steps))
        return rc


def format_status(st: dict, steps: int | None) -> str:
    total = f"/{steps}" if steps else ""
    succ = st.get("success_rate")
    succ_s = "-" if succ is None else f"{100 * succ:.0f}%"
    frac = st.get("update_time_frac")
    busy = "" if frac is None else f", {100 * frac:.0f}% of the time"
    return (f"env steps {st['env_steps']}{total} | updates {st['updates']} ({st['updates_per_s']}/s{busy}) | "
            f"labels {st['labels']} | rounds {st['reward_rounds']} | policy v{st['policy_version']} | "
            f"success {succ_s} | actors {len(st['actors'])} | dropped {sum(st['dropped'].values())}")
