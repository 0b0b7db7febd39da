"""bench/chaos.py's checks, and its 3-kill run: services killed with SIGKILL and restarted with the
same command line lose no committed label, never come back below their last checkpoint and leave
no process behind. The checks are shown to catch what they look for on made-up evidence first."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import _procs  # noqa: E402
import chaos  # noqa: E402


def test_victims_are_seeded_and_each_block_of_three_hits_learner_labeller_and_an_actor():
    v = chaos.victims(20, actors=4, seed=3)
    assert v == chaos.victims(20, actors=4, seed=3) and v != chaos.victims(20, actors=4, seed=4)
    for i in range(0, 18, 3):
        block = v[i:i + 3]
        assert "learner" in block and "labeller" in block and any(b.startswith("actor-") for b in block)
    assert {b for b in v if b.startswith("actor-")} <= {f"actor-{i}" for i in range(4)}


def _write(run: Path, status: dict | None = None, records: list[dict] = ()) -> None:
    if status is not None:
        (run / "status.json").write_text(json.dumps(status))
    with open(run / "metrics.jsonl", "a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def test_a_learner_back_below_its_newest_checkpoint_or_from_an_older_one_is_a_regression(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    w = chaos.Watch(tmp_path)
    for t, steps, version in ((1.0, 100, 1), (2.0, 300, 5)):
        _write(tmp_path, {"time": t, "env_steps": steps, "policy_version": version})
        w.sample()
    for steps in (100, 200):
        ckpt = tmp_path / "checkpoints" / f"ckpt_{steps:09d}.pt"
        ckpt.write_bytes(b"")
        _write(tmp_path, records=[{"kind": "checkpoint", "time": 1.5, "env_steps": steps, "path": str(ckpt),
                                   "policy_version": steps // 50}])
    assert w.regressions() == []  # before the kill all was well
    w.learner_killed(3.0)  # newest checkpoint: 200 steps, policy v4
    assert any("resumed from None" in f for f in w.regressions())  # a learner that never resumed
    # it resumes from the older checkpoint and reports 100 steps, v2
    _write(tmp_path, {"time": 4.0, "env_steps": 100, "policy_version": 2},
           [{"kind": "resume", "time": 3.5, "env_steps": 100, "checkpoint": str(tmp_path / "checkpoints" /
                                                                              "ckpt_000000100.pt")}])
    w.sample()
    _write(tmp_path, {"time": 5.0, "env_steps": 90, "policy_version": 2})  # and steps fall within a life
    w.sample()
    found = w.regressions()
    assert len(found) == 3, found
    assert any("below its checkpoint" in f for f in found) and any("not the newest" in f for f in found)
    assert any("100->90" in f for f in found)


def test_a_process_left_in_a_run_group_or_naming_its_folder_counts_as_an_orphan(tmp_path):
    marker = str(tmp_path / "run")
    in_group = subprocess.Popen(["sleep", "60"], start_new_session=True)
    named = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", marker])
    try:
        time.sleep(0.2)
        found = _procs.leftovers(marker, {in_group.pid})
        assert in_group.pid in found and named.pid in found
        assert _procs.leftovers(marker + "-other", set()) == []
    finally:
        for p in (in_group, named):
            p.send_signal(signal.SIGKILL)
            p.wait()
    assert _procs.leftovers(marker, {in_group.pid}) == []  # reaped: not an orphan any more


@pytest.mark.slow
def test_three_kills_lose_no_label_never_go_back_past_a_checkpoint_and_leave_no_orphan(tmp_path):
    # Bounded: a start, three recoveries and the drain each have their own timeout (~7 min in all).
    # The start includes the first reward round's one-off compile of the reward forward (~10 s
    # quiet, several times that on a saturated machine).
    res = chaos.run_chaos(tmp_path, kills=3, actors=4, seed=0, warmup_timeout=240, recover_timeout=60,
                          drain_timeout=60)
    assert [r["victim"] for r in res["recoveries"]] == chaos.victims(3, 4, 0)
    assert res["not_recovered"] == 0, res["recoveries"]
    assert res["caught_up"]  # the learner held every stored label before it was stopped
    assert res["labels_committed"] > 0 and res["labels_lost"] == 0, res
    assert res["resumes"] >= 1  # the learner was one of the victims and came back from a checkpoint
    assert res["regressions"] == []
    assert res["orphans"] == 0 and res["checkpoint_tmp_files"] == 0
    assert res["unplanned_exits"] == []  # nothing died that was not killed
    assert set(res["exit_codes"].values()) == {0}  # and every process stopped cleanly at the end
