"""Soak: `trend up`'s processes (learner, scripted labeller, explore actors, an eval actor) run for
N minutes; once a second every process's resident memory and open file descriptors are read from
/proc. After a warm-up (a fifth of the run, at least 20 s and at most 5 min: imports, buffers and
the first reward rounds settle) a least-squares line through each series gives its growth per hour.
A process that keeps growing leaks; a flat one does not, however large.

The run uses the services' default metrics sinks (TensorBoard beside metrics.jsonl), checkpoints
every 10 s and a reward round every 200 env steps, so every periodic path is exercised many times.

    python bench/soak.py --quick               # ~1 minute, 2 actors
    python bench/soak.py --minutes 30 --actors 8
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from _common import emit
from _procs import leftovers, open_fds, rss_bytes, slope_per_hour

from services.launcher import Launcher

CONFIG = """
run = "soak"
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
pool_episodes = 50
[sac]
batch_size = 32
hidden = 32
seed_steps = 100
[bc]
pretrain_steps = 20
[train]
total_steps = 100_000_000
eval_every = 1000
eval_episodes = 1
torch_threads = 1
[learner]
publish_every = 40
label_timeout_s = 10
checkpoint_every_s = 10
credit_slack = 100
status_every_s = 1
[actor]
policy_wait_s = 5
"""
MB = 1024 * 1024


def warmup_s(total_s: float) -> float:
    return min(300.0, max(20.0, total_s / 5))


def summarise(series: dict[str, list[tuple[float, int, int]]], t_warm: float) -> dict[str, dict]:
    """Per process, from (time, rss bytes, fds) samples: values after the warm-up and their slopes."""
    out = {}
    for name, rows in series.items():
        after = [r for r in rows if r[0] >= t_warm]
        if not after:
            out[name] = {"samples": 0}
            continue
        rss_slope = slope_per_hour([(t, rss / MB) for t, rss, _ in after])
        # The floor: each minute's smallest RSS. A checkpoint briefly holds a copy of the replay and
        # the labels, so single samples ride on transients that grow with the data; a leak raises
        # the floor too, a transient does not.
        floors: dict[int, tuple[float, int]] = {}
        for t, rss, _ in after:
            m = int(t // 60)
            if m not in floors or rss < floors[m][1]:
                floors[m] = (t, rss)
        floor_slope = slope_per_hour([(t, rss / MB) for t, rss in floors.values()])
        fd_slope = slope_per_hour([(t, float(fds)) for t, _, fds in after])
        out[name] = {"samples": len(after),
                     "rss_mb_first": round(after[0][1] / MB, 1), "rss_mb_last": round(after[-1][1] / MB, 1),
                     "rss_mb_per_hour": None if rss_slope is None else round(rss_slope, 1),
                     "rss_mb_max": round(max(r[1] for r in after) / MB, 1),
                     "rss_floor_mb_per_hour": None if floor_slope is None else round(floor_slope, 1),
                     "fds_first": after[0][2], "fds_last": after[-1][2],
                     "fds_per_hour": None if fd_slope is None else round(fd_slope, 1)}
    return out


def run_soak(work: Path, minutes: float, actors: int) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    conf = work / "soak.toml"
    conf.write_text(CONFIG)
    la = Launcher(str(conf), work / "run", actors, steps=None, extra_env={"MUJOCO_GL": "egl"})
    total = 60.0 * minutes
    series: dict[str, list[tuple[float, int, int]]] = {}
    at_warm: dict = {}  # the learner's status when the fit window opens: what its data grew by after
    exits: dict[str, int] = {}
    groups: set[int] = set()
    t0 = time.time()
    try:
        la.start_all()
        groups = {c.proc.pid for c in la.children}
        while time.time() - t0 < total:
            tick = time.time()
            for c in la.children:
                if c.name in exits:
                    continue
                rc = c.proc.poll()
                rss, fds = rss_bytes(c.proc.pid), open_fds(c.proc.pid)
                if rc is not None or rss is None or fds is None:
                    exits[c.name] = c.proc.wait()  # nobody stops a child during a soak: a finding
                    continue
                series.setdefault(c.name, []).append((tick - t0, rss, fds))
            if not at_warm and tick - t0 >= warmup_s(total):
                at_warm = _status(la.run_dir)
            time.sleep(max(0.0, 1.0 - (time.time() - tick)))
        st = _status(la.run_dir)
    finally:
        la.stop()
    with open(work / "series.jsonl", "w") as f:  # every sample, to re-fit or plot (--keep keeps it)
        for name, rows in series.items():
            f.write(json.dumps({"process": name, "t": [r[0] for r in rows], "rss": [r[1] for r in rows],
                                "fds": [r[2] for r in rows]}) + "\n")
    orphans = leftovers(str(la.run_dir), groups)
    procs = summarise(series, warmup_s(total))
    # the learner's replay and label set grow by design (bounded by capacity and budget)
    steps_in_fit = st.get("env_steps", 0) - at_warm.get("env_steps", 0)
    labels_in_fit = st.get("labels", 0) - at_warm.get("labels", 0)
    worst = max((p.get("rss_mb_per_hour") or 0.0 for p in procs.values()), default=None)
    worst_floor = max((p.get("rss_floor_mb_per_hour") or 0.0 for p in procs.values()), default=None)
    worst_fd = max((p.get("fds_per_hour") or 0.0 for p in procs.values()), default=None)
    return {"bench": "soak", "minutes": minutes, "actors": actors, "warmup_s": warmup_s(total), "processes": procs,
            "max_rss_mb_per_hour": worst, "max_rss_floor_mb_per_hour": worst_floor,
            "max_fds_per_hour": worst_fd, "unexpected_exits": exits,
            "orphans": len(orphans), "env_steps": st.get("env_steps"), "labels": st.get("labels"),
            "reward_rounds": st.get("reward_rounds"),
            "env_steps_in_fit": steps_in_fit, "labels_in_fit": labels_in_fit, "wall_s": round(time.time() - t0, 1),
            "learner_data_mb_per_hour": _data_rate(steps_in_fit, labels_in_fit, total - warmup_s(total))
            if st and at_warm else None}


def _data_rate(steps: int, labels: int, fit_s: float) -> float | None:
    """The learner's replay rows and stored pairs added in the fitted window, in MB an hour: the
    growth its slope should show if nothing else grows."""
    if fit_s <= 0:
        return None
    row, pair = data_bytes()
    return round((steps * row + labels * pair) / MB / (fit_s / 3600), 1)


def data_bytes(obs_dim: int = 39, act_dim: int = 4, seg_len: int = 20) -> tuple[int, int]:
    """What one env step (a replay row) and one label (a stored pair) take in the learner's arrays."""
    from trend_core.replay import ReplayBuffer
    from trend_core.reward_training import PreferenceDataset

    rb, pd = ReplayBuffer(obs_dim, act_dim, 1), PreferenceDataset(obs_dim, act_dim, seg_len, 1)
    row = sum(a.nbytes for a in (rb.obs, rb.next_obs, rb.act, rb.reward, rb.not_done))
    pair = sum(a.nbytes for a in (pd.obs, pd.act, pd.y, pd.y_true))
    return row, pair


def _status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "status.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--actors", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="1 minute, 2 actors")
    ap.add_argument("--keep", type=Path, default=None, help="run in this folder and keep it")
    a = ap.parse_args()
    minutes, actors = (1.0, 2) if a.quick else (a.minutes, a.actors)
    if a.keep is not None:
        res = run_soak(a.keep, minutes, actors)
    else:
        with tempfile.TemporaryDirectory(prefix="trend-soak-") as d:
            res = run_soak(Path(d), minutes, actors)
    res["quick"] = a.quick
    print(f"{'process':<10} {'RSS MB':>15} {'MB/h':>8} {'floor MB/h':>10} {'fds':>9} {'fds/h':>8}")
    for name, p in res["processes"].items():
        if p.get("samples"):
            print(f"{name:<10} {p['rss_mb_first']:>7}->{p['rss_mb_last']:<7} {p['rss_mb_per_hour']!s:>8} "
                  f"{p['rss_floor_mb_per_hour']!s:>10} {p['fds_first']:>4}->{p['fds_last']:<4} "
                  f"{p['fds_per_hour']!s:>8}")
    print(f"learner's data (replay rows + stored pairs) in the fitted window: {res['learner_data_mb_per_hour']} MB/h")
    print(f"{res['minutes']} min, {res['actors']} actors, warm-up {res['warmup_s']:.0f} s | env steps "
          f"{res['env_steps']} | exits {res['unexpected_exits'] or 'none'} | orphans {res['orphans']}")
    emit(res)


if __name__ == "__main__":
    main()
