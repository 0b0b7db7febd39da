"""The services as separate OS processes over real Zenoh on loopback (what `trend up` starts)."""

from __future__ import annotations

import os
import signal
import sqlite3
import sys
from pathlib import Path

import pytest

from services.launcher import Launcher, format_status
from tests.svc_helpers import metrics, since_resume, status, stored_labels, wait_for, write_config

pytestmark = pytest.mark.slow


@pytest.fixture
def launcher_factory(tmp_path):
    made: list[Launcher] = []

    def make(actors: int = 2, steps: int | None = None, **cfg) -> Launcher:
        conf = write_config(tmp_path / f"cfg{len(made)}.toml", **cfg)
        la = Launcher(str(conf), tmp_path / f"run{len(made)}", actors, steps, extra_env={"MUJOCO_GL": "egl"})
        made.append(la)
        return la

    yield make
    for la in made:
        la.stop(timeout=10)
        for c in la.children:  # the test's own kill -9 victims are taken out of la.children
            assert c.proc.returncode != -signal.SIGKILL, f"{c.name} did not stop on SIGTERM; it was killed"
            assert not _group_alive(c.proc.pid), f"a process of {c.name}'s group is still running"


def _group_alive(pgid: int) -> list[int]:
    """Live (not zombie) processes in a process group: what a child may have left behind."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def test_trend_up_runs_actors_learner_labeller_and_eval_to_completion(launcher_factory):
    # A 30 s label timeout: on a loaded machine the labeller can be slower than the default 5 s,
    # and this test asserts that no query is ever abandoned.
    la = launcher_factory(actors=2, steps=1000, label_timeout=30)
    rc = la.run(display=False, max_wall_s=240)
    assert rc == 0
    st = status(la.run_dir)
    assert st["done"] and st["final"] and st["env_steps"] >= 1000
    # segments arrived from both actors
    assert set(st["received"]) == {"actor-0", "actor-1"} and min(st["received"].values()) > 0
    # the labeller answered every query, and the reward ensemble trained on them
    rounds = metrics(la.run_dir, "reward")
    assert len(rounds) >= 3 and all(r["abandoned"] == 0 for r in rounds)
    assert st["labels"] == stored_labels(la.run_dir) == sum(r["labels_new"] for r in rounds)
    # weight versions rose and the actors adopted them (the version inside their segments rose)
    assert st["policy_version"] > 5
    for first, last in st["segment_versions"].values():
        assert last > first
    # eval episodes were reported and aggregated
    assert len(metrics(la.run_dir, "eval")) >= 2
    # updates kept the configured ratio of 1 per env step from the first round on. That round is due
    # at the 100 seed steps; on a loaded machine a segment or two more may be in before it is asked.
    first = rounds[0]["asked_at"]
    assert 100 <= first <= 160 and st["updates"] == st["env_steps"] - first
    # the learner's share of wall time in updates is measured and shown on the status line
    assert 0.0 < st["update_time_frac"] <= 1.0
    assert f"{100 * st['update_time_frac']:.0f}% of the time" in format_status(st, 1000)
    # every process exited cleanly, the learner with a final checkpoint at the last env step
    assert {c.name: c.proc.returncode for c in la.children} == {c.name: 0 for c in la.children}
    ckpts = sorted((la.run_dir / "checkpoints").glob("ckpt_*.pt"))
    assert ckpts and ckpts[-1].name == f"ckpt_{st['env_steps']:09d}.pt", ckpts
    for name in ("learner", "labeller", "actor-0", "actor-1", "eval-0"):
        assert (la.run_dir / "logs" / f"{name}.log").exists()


def test_learner_killed_and_restarted_resumes_and_holds_every_stored_label(launcher_factory):
    la = launcher_factory(actors=2, steps=1600, ckpt_s=2.0)
    la.start_all()

    def round_after_checkpoint():  # labels exist that the last checkpoint does not hold
        ckpts, rounds = metrics(la.run_dir, "checkpoint"), metrics(la.run_dir, "reward")
        return ckpts and len(rounds) >= 2 and rounds[-1]["time"] > ckpts[-1]["time"]

    wait_for(round_after_checkpoint, 60, "a reward round after a checkpoint")
    learner = la.child("learner")
    os.kill(learner.proc.pid, signal.SIGKILL)
    learner.proc.wait()
    before = stored_labels(la.run_dir)
    la.children.remove(learner)
    la.start_learner()
    wait_for(lambda: metrics(la.run_dir, "resume"), 60, "the learner to resume")
    wait_for(lambda: since_resume(la.run_dir, "recovered"), 60, "the labels stored since the checkpoint")
    wait_for(lambda: la.child("learner").proc.poll() is not None, 120, "the run to finish")
    assert la.child("learner").proc.returncode == 0
    st = status(la.run_dir)
    assert st["done"] and st["env_steps"] >= 1600
    rec = since_resume(la.run_dir, "recovered")[0]  # the resume's (a labeller joining may start another)
    assert rec["recovered_labels"] > 0  # labels stored after the checkpoint came back from the labeller
    assert rec["label_seq"] >= before
    # once recovered, the learner holds exactly every stored label up to its cursor
    with sqlite3.connect(la.run_dir / "labeller" / "labels.sqlite3") as c:
        upto = c.execute("SELECT COUNT(*) FROM labels WHERE seq <= ?", (rec["label_seq"],)).fetchone()[0]
    assert rec["labels"] == upto
    total = stored_labels(la.run_dir)
    assert total >= before
    assert st["labels"] == total  # every label the labeller stored is in the learner's dataset


def test_labeller_killed_and_restarted_loses_no_label_and_learner_carries_on(launcher_factory):
    la = launcher_factory(actors=1, steps=1400, label_timeout=2.0)
    la.start_all()
    wait_for(lambda: status(la.run_dir).get("reward_rounds", 0) >= 2, 60, "two reward rounds")
    lab = la.child("labeller")
    os.kill(lab.proc.pid, signal.SIGKILL)
    lab.proc.wait()
    stored = stored_labels(la.run_dir)
    steps_at_kill = status(la.run_dir)["env_steps"]
    la.children.remove(lab)
    la.start_labeller()
    wait_for(lambda: la.child("learner").proc.poll() is not None, 120, "the run to finish")
    st = status(la.run_dir)
    assert st["done"] and st["env_steps"] > steps_at_kill
    assert stored_labels(la.run_dir) >= stored > 0
    assert st["labels"] == stored_labels(la.run_dir)
    assert len(metrics(la.run_dir, "reward")) > 2  # rounds went on after the restart


def test_killed_actor_is_noticed_and_late_actor_gets_latest_weights(launcher_factory):
    la = launcher_factory(actors=2, steps=2000)
    la.start_all()
    wait_for(lambda: status(la.run_dir).get("policy_version", 0) >= 4, 60, "a few policy versions")
    a1 = la.child("actor-1")
    os.kill(a1.proc.pid, signal.SIGKILL)
    a1.proc.wait()
    la.children.remove(a1)
    wait_for(lambda: any(r["id"] == "actor-1" for r in metrics(la.run_dir, "left")), 30, "the learner to notice")
    steps = status(la.run_dir)["env_steps"]
    wait_for(lambda: status(la.run_dir)["env_steps"] > steps + 100, 60, "progress with one actor")
    version_now = status(la.run_dir)["policy_version"]
    la.start_actor(5)  # a late actor
    wait_for(lambda: "actor-5" in status(la.run_dir).get("segment_versions", {}), 60, "the late actor's segments")
    first_version = status(la.run_dir)["segment_versions"]["actor-5"][0]
    assert first_version >= version_now > 1


def test_garbage_wrong_shapes_and_nan_on_the_segment_key_are_counted_and_dropped(launcher_factory):
    import numpy as np
    import zenoh

    from services.bus import trend_pb2 as pb
    from services.bus.codec import encode_segment
    from services.bus.keys import Keys
    from services.bus.session import open_session
    from services.config import BusConfig
    from trend_core.segments import Segment

    la = launcher_factory(actors=1, steps=100_000)
    la.start_all()
    wait_for(lambda: status(la.run_dir).get("env_steps", 0) > 0, 60, "the run to start")
    keys = Keys("t")

    def seg(obs_rows=21, obs_cols=39, nan=False, act=0.0):
        obs = np.zeros((obs_rows, obs_cols), np.float32)
        if nan:
            obs[3, 3] = np.nan
        return Segment(obs=obs, actions=np.full((20, 4), act, np.float32), rewards=np.zeros(20, np.float32),
                       successes=np.zeros(20, bool), terminals=np.zeros(20, bool), actor="evil")

    s = open_session(BusConfig(connect=[la.endpoint]))
    try:
        wait_for(lambda: list(s.liveliness().get(keys.alive_all, timeout=1.0)), 20, "the bus")
        key = keys.segment("evil")
        bad = [b"\xff\x00garbage" * 10, encode_segment(seg(obs_rows=7), "t", "button-press-v3").SerializeToString(),
               encode_segment(seg(obs_cols=38), "t", "button-press-v3").SerializeToString(),
               encode_segment(seg(nan=True), "t", "button-press-v3").SerializeToString(),
               encode_segment(seg(act=3.0), "t", "button-press-v3").SerializeToString(),
               encode_segment(seg(), "other-run", "button-press-v3").SerializeToString(),
               encode_segment(seg(), "t", "hammer-v3").SerializeToString()]
        m = pb.Segment()
        m.CopyFrom(encode_segment(seg(), "t", "button-press-v3"))
        m.steps.f32 = m.steps.f32[:-4]  # truncated block
        bad.append(m.SerializeToString())
        for payload in bad:
            s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        want = {"segment:undecodable", "segment:bad_shape", "segment:non_finite", "segment:out_of_range",
                "segment:wrong_run", "segment:wrong_task", "segment:bad_size"}
        wait_for(lambda: want <= set(status(la.run_dir).get("dropped", {})), 30, f"drops {want}")
    finally:
        s.close()
    steps = status(la.run_dir)["env_steps"]
    wait_for(lambda: status(la.run_dir)["env_steps"] > steps, 30, "the learner to keep going")
    assert la.child("learner").proc.poll() is None
    assert "evil" not in status(la.run_dir)["received"]


def test_role_commands_start_alone_and_reject_bad_config(tmp_path):
    import subprocess

    conf = write_config(tmp_path / "c.toml")
    env = dict(os.environ, TREND_LEARNER__PUBLISH_EVERY="0")
    r = subprocess.run([sys.executable, "-m", "services.cli", "learner", "-c", str(conf), "--run-dir",
                        str(tmp_path / "r")], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "learner.publish_every" in r.stderr


def test_an_actor_with_several_envs_feeds_the_learner_and_keeps_the_ratio(tmp_path):
    # With pink exploration noise (sac.noise_beta): each env draws its own sequence an episode, and
    # the batched policy call takes one row of it per env.
    conf = write_config(tmp_path / "c.toml", steps=800)
    la = Launcher(str(conf), tmp_path / "run", actors=1, steps=800,
                  extra_env={"MUJOCO_GL": "egl", "TREND_ACTOR__NUM_ENVS": "3", "TREND_SAC__NOISE_BETA": "1"})
    assert la.run(display=False, max_wall_s=240) == 0
    st = status(la.run_dir)
    assert st["done"] and st["env_steps"] >= 800 and st["updates"] == st["env_steps"] - 100
    episodes = {r["episode"] for r in metrics(la.run_dir, "train")}
    assert len(episodes) >= 6  # three envs, each finishing its own 100-step episodes


def test_reward_rounds_train_on_their_own_thread_while_sac_and_the_actors_go_on(tmp_path):
    # Lockstep credits (one 20-step segment of slack): an actor only steps on while updates are made.
    # Rounds made slow on purpose (two pairs a minibatch, 30 epochs) so each spans many env steps.
    conf = write_config(tmp_path / "c.toml", steps=1400, slack=20, label_timeout=30, reward_training="background")
    la = Launcher(str(conf), tmp_path / "up", 1, 1400, extra_env={"MUJOCO_GL": "egl"},
                  overrides=["reward.batch_size=2", "reward.epochs=30", "reward.early_stop_acc=1.0"])
    assert la.run(display=False, max_wall_s=300) == 0
    st = status(la.run_dir)
    rounds = metrics(la.run_dir, "reward")
    # How many background rounds land in 1,400 steps depends on how fast SAC runs beside them (three on
    # an AVX-512 CPU, four on an AVX2 one): the inline round and at least two in the background.
    assert st["done"] and st["env_steps"] >= 1400 and len(rounds) >= 3
    # The first round is inline (nothing learns before it); later ones land env steps after they
    # started, which the actor could only take because SAC went on updating meanwhile.
    assert rounds[0]["env_steps"] == rounds[0]["started_at"]
    later = [r["env_steps"] - r["started_at"] for r in rounds[1:]]
    assert max(later) > 40, later
    assert all(r["train_s"] > 0 for r in rounds)
    # Each trained on the labels in when it started: every label reached a round, none twice.
    assert [r["labels_total"] for r in rounds] == sorted(r["labels_total"] for r in rounds)
    assert st["labels"] == rounds[-1]["labels_total"] == sum(r["labels_new"] for r in rounds)
    # The update ratio held throughout (one per env step from the first round on).
    assert st["updates"] == st["env_steps"] - rounds[0]["asked_at"]
    assert not st["reward_training"]  # the last round landed before the final checkpoint
