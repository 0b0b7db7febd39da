"""Chaos: `trend up`'s processes (learner, scripted labeller, explore actors, an eval actor), with a
service killed by SIGKILL every few seconds and restarted with the same command line.

`trend up` itself restarts nothing (a child that dies with an error stops the whole run), so the
processes are started here exactly as its Launcher starts them, and a supervisor in this process
plays compose's ``restart: unless-stopped``: a dead child is started again with its own command line.
Victims cycle through a seeded shuffle of (learner, labeller, an actor), the actor drawn by the same
seed, so every role is hit once in any three kills. After each kill the next waits until the victim
is back (learner: resumed and done recovering labels; labeller: answering and seen by the learner;
actor: seen again by the learner), plus a seeded 2-5 s gap.

At the end the actors are stopped, the labeller finishes what it was asked and the learner catches
up, then labeller and learner are stopped in order. Proved from the files the run left:
  labels lost   committed labels (labeller's SQLite) absent from the learner's final checkpoint
  regressions   a resumed learner below the newest checkpoint at its kill (env steps or policy
                version), a resume from an older checkpoint, or steps / versions falling within one
                incarnation (status.json sampled every 0.2 s)
  orphans       live processes of the run after the stop (by run folder or process group, /proc)

    python bench/chaos.py --quick       # 3 kills
    python bench/chaos.py --kills 20
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import sqlite3
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from _common import emit
from _procs import leftovers

from services.launcher import Child, Launcher

CONFIG = """
run = "chaos"
[env]
episode_length = 100
[reward]
hidden = 32
segment_length = 20
epochs = 2
[query]
interval_steps = 200
per_round = 10
budget = 1_000_000
[sac]
batch_size = 32
hidden = 32
seed_steps = 100
[bc]
pretrain_steps = 20
[train]
total_steps = 100_000_000
eval_every = 400
eval_episodes = 1
torch_threads = 1
sinks = []
[learner]
publish_every = 40
label_timeout_s = 5
checkpoint_every_s = {ckpt_s}
credit_slack = 100
status_every_s = 0.2
[actor]
policy_wait_s = 5
"""
ROLES = ("learner", "labeller", "actor")


def victims(kills: int, actors: int, seed: int) -> list[str]:
    """Seeded victims: each block of three is a shuffle of the roles (an actor drawn at random)."""
    rng = random.Random(seed)
    out: list[str] = []
    while len(out) < kills:
        block = list(ROLES)
        rng.shuffle(block)
        out += [f"actor-{rng.randrange(actors)}" if r == "actor" else r for r in block]
    return out[:kills]


class Supervisor:
    """compose's ``restart: unless-stopped`` for a Launcher's children, polled from the caller's
    thread: the launcher sets PR_SET_PDEATHSIG, which fires when the *thread* that spawned a child
    ends, so a supervisor thread would take its children down with it."""

    def __init__(self, la: Launcher):
        self.la = la
        self.groups = {c.proc.pid for c in la.children}  # each child leads its own session / group
        self.killed: set[str] = set()
        self.restarts: dict[str, float] = {}  # name -> when it was last started again
        self.unplanned: list[tuple[str, int]] = []  # exits nobody asked for: a crash is a finding

    def kill(self, name: str) -> float:
        c = self.la.child(name)
        self.killed.add(name)
        os.kill(c.proc.pid, signal.SIGKILL)
        c.proc.wait()
        return time.time()

    def poll(self) -> None:
        for c in list(self.la.children):
            rc = c.proc.poll()
            if rc is None:
                continue
            if c.name not in self.killed:
                self.unplanned.append((c.name, rc))
            self.killed.discard(c.name)
            self.la.children.remove(c)
            new: Child = self.la.spawn(c.name, list(c.proc.args), self.la._env())
            self.groups.add(new.proc.pid)
            self.restarts[c.name] = time.time()


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _metrics(run_dir: Path, kind: str) -> list[dict]:
    out = []
    try:
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # being written
            continue
        if rec.get("kind") == kind:
            out.append(rec)
    return out


@dataclass
class Incarnation:
    """One learner process: what it must not fall below, and what its status files said."""
    started: float
    floor_steps: int = 0
    floor_version: int = 0
    floor_checkpoint: str | None = None
    samples: list[tuple[float, int, int]] = field(default_factory=list)  # (status time, steps, version)


class Watch:
    """Samples the learner's status.json; attributes each sample to the incarnation that wrote it."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.lives = [Incarnation(0.0)]
        self._last_time = 0.0

    def sample(self) -> dict:
        st = _json(self.run_dir / "status.json")
        t = st.get("time", 0.0)
        if t > self._last_time:
            self._last_time = t
            life = next(x for x in reversed(self.lives) if x.started <= t)
            life.samples.append((t, int(st["env_steps"]), int(st["policy_version"])))
        return st

    def learner_killed(self, restarted_after: float) -> None:
        """The newest checkpoint now on disk (the victim writes nothing more) is the floor."""
        ckpts = sorted((self.run_dir / "checkpoints").glob("ckpt_*.pt"))
        life = Incarnation(restarted_after)
        if ckpts:
            rec = [r for r in _metrics(self.run_dir, "checkpoint") if r.get("path") == str(ckpts[-1])]
            life.floor_checkpoint = str(ckpts[-1])
            life.floor_steps = int(ckpts[-1].stem.split("_")[1])
            life.floor_version = int(rec[-1].get("policy_version", 0)) if rec else 0
        self.lives.append(life)

    def regressions(self) -> list[str]:
        out = []
        resumes = _metrics(self.run_dir, "resume")
        for i, life in enumerate(self.lives):
            for (t0, s0, v0), (_, s1, v1) in zip(life.samples, life.samples[1:], strict=False):
                if s1 < s0 or v1 < v0:
                    out.append(f"incarnation {i}: steps {s0}->{s1}, version {v0}->{v1} at {t0:.1f}")
            if i == 0:
                continue
            if life.samples:
                _, s, v = life.samples[0]
                if s < life.floor_steps or v < life.floor_version:
                    out.append(f"incarnation {i} came back at steps {s} v{v}, below its checkpoint "
                               f"({life.floor_steps}, v{life.floor_version})")
            mine = [r for r in resumes if r["time"] >= life.started]
            if life.floor_checkpoint and (not mine or mine[0].get("checkpoint") != life.floor_checkpoint):
                out.append(f"incarnation {i} resumed from {mine[0].get('checkpoint') if mine else None}, "
                           f"not the newest {life.floor_checkpoint}")
        return out


def _db(run_dir: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{run_dir / 'labeller' / 'labels.sqlite3'}?mode=ro", uri=True, timeout=10)


def _store_state(run_dir: Path) -> tuple[int, int]:
    """(highest label seq, queries stored but not answered)."""
    try:
        with _db(run_dir) as c:
            top = c.execute("SELECT COALESCE(MAX(seq), 0) FROM labels").fetchone()[0]
            open_ = c.execute("SELECT COUNT(*) FROM queries q LEFT JOIN labels l ON l.query_id = q.id "
                              "WHERE l.seq IS NULL AND q.status IN ('pending', 'failed')").fetchone()[0]
    except sqlite3.Error:
        return 0, 1
    return top, open_


class Chaos:
    def __init__(self, work: Path, actors: int, seed: int, ckpt_s: float):
        work.mkdir(parents=True, exist_ok=True)
        conf = work / "chaos.toml"
        conf.write_text(CONFIG.format(ckpt_s=ckpt_s))
        self.la = Launcher(str(conf), work / "run", actors, steps=None, extra_env={"MUJOCO_GL": "egl"})
        self.run_dir = self.la.run_dir
        self.rng = random.Random(seed + 1)
        self.watch = Watch(self.run_dir)
        self.sup: Supervisor | None = None
        self.recoveries: list[dict] = []
        self.caught_up = False  # the learner held every stored label before the ordered stop

    def tick_until(self, cond: Callable[[dict], object], timeout: float) -> bool:
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.sup is not None:
                self.sup.poll()
            if cond(self.watch.sample()):
                return True
            time.sleep(0.2)
        return False

    def _joined_since(self, name: str, t: float) -> bool:
        return any(r.get("id") == name and r["time"] > t for r in _metrics(self.run_dir, "joined"))

    def _back(self, victim: str, t_kill: float, steps_at_kill: int) -> Callable[[dict], bool]:
        def learner(st: dict) -> bool:
            return st.get("time", 0) > t_kill and not st.get("recovering", True)

        def labeller(st: dict) -> bool:
            lab = _json(self.run_dir / "labeller" / "status.json")
            return lab.get("time", 0) > t_kill and self._joined_since(victim, t_kill)

        def actor(st: dict) -> bool:
            return self._joined_since(victim, t_kill) and st.get("env_steps", 0) > steps_at_kill

        return {"learner": learner, "labeller": labeller}.get(victim, actor)

    def start(self, warmup_timeout: float) -> None:
        self.la.start_all()
        self.sup = Supervisor(self.la)
        # Kills begin once there is a checkpoint to resume from and labels to lose.
        ok = self.tick_until(lambda st: st.get("reward_rounds", 0) >= 1 and st.get("labels", 0) > 0
                             and any((self.run_dir / "checkpoints").glob("ckpt_*.pt")), warmup_timeout)
        if not ok:
            raise RuntimeError(f"no reward round and checkpoint within {warmup_timeout:.0f}s; logs in "
                               f"{self.run_dir / 'logs'}")

    def kill(self, victim: str, recover_timeout: float) -> None:
        self.tick_until(lambda st: False, self.rng.uniform(2.0, 5.0))
        steps = self.watch.sample().get("env_steps", 0)
        t_kill = self.sup.kill(victim)
        if victim == "learner":
            self.watch.learner_killed(t_kill)
        back = self.tick_until(self._back(victim, t_kill, steps), recover_timeout)
        self.recoveries.append({"victim": victim, "recovered": back,
                                "recovery_s": round(time.time() - t_kill, 2) if back else None})

    def drain_and_stop(self, timeout: float) -> float:
        """Actors stop; the labeller answers what it holds and the learner catches up; then stop in order."""
        t0 = time.time()
        self.sup.poll()  # a victim of the last moment comes back before the ordered stop
        actors = [c for c in self.la.children if c.name not in ("learner", "labeller")]
        for c in actors:
            c.proc.send_signal(signal.SIGTERM)
        for c in actors:
            c.proc.wait(60)

        def caught_up(st: dict) -> bool:
            top, open_ = _store_state(self.run_dir)
            return open_ == 0 and st.get("label_seq", -1) >= top and not st.get("recovering", True)

        self.sup_done = self.sup
        self.sup = None  # nothing is restarted from here on
        self.caught_up = self.tick_until(caught_up, timeout)
        drain = time.time() - t0
        self.la.stop()
        return drain

    def verify(self) -> dict:
        from trend_core.runfolder import RunFolder

        with _db(self.run_dir) as c:
            committed = dict(c.execute("SELECT query_id, seq FROM labels").fetchall())
        final = sorted((self.run_dir / "checkpoints").glob("ckpt_*.pt"))[-1]
        state = RunFolder.load_checkpoint(final)
        held = set(state["learner"]["labels_seen"])
        lost = sorted(q for q in committed if q not in held)
        cursor = state["service"]["label_seq"]
        orphans = leftovers(str(self.run_dir), self.sup_done.groups)
        for pid in orphans:  # counted; then cleaned up, so the benchmark leaves nothing behind either
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        return {"labels_committed": len(committed), "labels_lost": len(lost),
                "labels_lost_beyond_cursor": sum(committed[q] > cursor for q in lost),
                "resumes": len(_metrics(self.run_dir, "resume")), "regressions": self.watch.regressions(),
                "orphans": len(orphans), "unplanned_exits": self.sup_done.unplanned,
                "checkpoint_tmp_files": len(list((self.run_dir / "checkpoints").glob("*.tmp"))),
                "exit_codes": {ch.name: ch.proc.returncode for ch in self.la.children},
                "final_env_steps": _json(self.run_dir / "status.json").get("env_steps")}


def run_chaos(work: Path, kills: int = 3, actors: int = 4, seed: int = 0, ckpt_s: float = 3.0,
              warmup_timeout: float = 240, recover_timeout: float = 120, drain_timeout: float = 90) -> dict:
    t0 = time.time()
    ch = Chaos(work, actors, seed, ckpt_s)
    try:
        ch.start(warmup_timeout)
        warm = time.time() - t0
        for victim in victims(kills, actors, seed):
            ch.kill(victim, recover_timeout)
        drain = ch.drain_and_stop(drain_timeout)
    finally:
        if ch.sup is not None:
            ch.sup_done = ch.sup
        ch.la.stop(timeout=20)
    out = {"bench": "chaos", "kills": kills, "actors": actors, "seed": seed, **ch.verify()}
    times = [r["recovery_s"] for r in ch.recoveries if r["recovery_s"] is not None]
    out.update(longest_recovery_s=max(times, default=None),
               not_recovered=sum(not r["recovered"] for r in ch.recoveries), recoveries=ch.recoveries,
               caught_up=ch.caught_up, warmup_s=round(warm, 1), drain_s=round(drain, 1),
               wall_s=round(time.time() - t0, 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--actors", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="3 kills")
    ap.add_argument("--keep", type=Path, default=None, help="run in this folder and keep it")
    a = ap.parse_args()
    kills = 3 if a.quick else a.kills
    if a.keep is not None:
        res = run_chaos(a.keep, kills, a.actors, a.seed)
    else:
        with tempfile.TemporaryDirectory(prefix="trend-chaos-") as d:
            res = run_chaos(Path(d), kills, a.actors, a.seed)
    res["quick"] = a.quick
    for r in res["recoveries"]:
        print(f"  kill {r['victim']:<9} back after {r['recovery_s']} s")
    print(f"kills {res['kills']} | labels committed {res['labels_committed']} lost {res['labels_lost']} | "
          f"resumes {res['resumes']} | longest recovery {res['longest_recovery_s']} s | orphans {res['orphans']} | "
          f"regressions {len(res['regressions'])} | unplanned exits {len(res['unplanned_exits'])}")
    emit(res)


if __name__ == "__main__":
    main()
