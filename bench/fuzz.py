"""Fuzzing the services over the bus: mutated copies of valid messages of every type, sent at a
running learner, labeller and actor (each its own process, behind a `trend router` on loopback).

Mutations: bit flips, truncation, junk appended, random bytes, an empty payload, and structured ones
on the decoded message — wrong run, wrong dtype, huge or mismatched shapes, NaN / inf in arrays or
scalars, actions out of range, unknown label choices, garbage policy weights, huge ids and counters.
Every mutant is also judged here with the receiving service's own checks ("valid"). Afterwards each
service must still be alive and still do its job: the actor's segments still reach the learner, and
the labeller still labels a fresh query.

Counts per message type: sent, valid (what the receiver's own checks, run here, accept), dropped
(the receiver's drop counters; the actor exports none, so null there), accepted (segments: counted
at the learner per actor id; others: sent - dropped), unaccounted (sent - dropped - accepted: lost
between the wire and the checks). Crashes must be 0. The learner checks a segment's physics on
arrival (it forwards it to the labeller unread), so none of its own queries carries physics that the
labeller would reject.

    python bench/fuzz.py --quick      # < 1 minute: 25 mutants a type
    python bench/fuzz.py --n 400
"""

from __future__ import annotations

import argparse
import io
import json
import math
import queue
import random
import socket
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from _common import emit, spawn_cli

RUN, TASK, OBS_DIM, ACT_DIM, SEG_LEN = "fuzz", "button-press-v3", 39, 4, 20
CONFIG = f"""
run = "{RUN}"
[env]
task = "{TASK}"
episode_length = 100
[reward]
hidden = 32
segment_length = {SEG_LEN}
epochs = 1
[query]
interval_steps = 200
per_round = 10
[sac]
batch_size = 32
hidden = 32
seed_steps = 100
[bc]
pretrain_steps = 10
[train]
total_steps = 10_000_000
eval_every = 100_000
torch_threads = 1
[learner]
publish_every = 50
label_timeout_s = 5
# Accepted fuzz segments count as env steps that earn updates; with lockstep credits the real actor
# would then wait for the learner to work them off (minutes on a loaded machine), and the check
# that its segments still arrive would time out for a reason that is not the fuzz's subject.
credit_slack = 100_000_000
status_every_s = 0.3
[actor]
policy_wait_s = 2
"""
TYPES = ("segment", "eval", "label", "query", "policy", "control")


# ---- valid messages -----------------------------------------------------------------------------
def templates(cfg) -> tuple[dict[str, bytes], dict[str, bytes]]:
    """A valid message of each type, and the two query segments in earlier senders' layout."""
    import numpy as np
    import torch

    from services.bus import trend_pb2 as pb
    from services.bus.codec import encode_segment, encode_segment_arrays
    from trend_core.envs import MetaWorldEnv
    from trend_core.sac import Actor as PolicyNet
    from trend_core.segments import SegmentRecorder

    env = MetaWorldEnv(TASK, seed=3, episode_length=3 * SEG_LEN)
    rng = np.random.default_rng(0)
    obs, segs = env.reset(), []
    for _ in range(2):
        rec = SegmentRecorder(SEG_LEN)
        rec.start(obs, env)
        for _ in range(SEG_LEN):
            a = rng.uniform(-1, 1, ACT_DIM).astype(np.float32)
            obs, r, s, _ = env.step(a)
            rec.record(a, obs, r, s, env)
        segs.append(rec.emit("fuzz", 0, 0))
    env.close()
    seg = encode_segment(segs[0], RUN, TASK, seq=1)
    query = pb.PreferenceQuery(run=RUN, id=1, task=TASK, round=0, created=time.time())
    encode_segment(segs[0], RUN, TASK, out=query.seg0)
    encode_segment(segs[1], RUN, TASK, out=query.seg1)
    sc = cfg.sac
    net = PolicyNet(OBS_DIM, ACT_DIM, sc.hidden, sc.layers, sc.log_std_min, sc.log_std_max)
    buf = io.BytesIO()
    torch.save(net.state_dict(), buf)
    legacy = {side: encode_segment_arrays(s, RUN, TASK, seq=1).SerializeToString()
              for side, s in zip(("seg0", "seg1"), segs, strict=True)}
    return {
        "segment": seg.SerializeToString(),
        "eval": pb.EvalReport(run=RUN, actor="fuzz", policy_version=1, policy_env_steps=100, episode_return=3.5,
                              success=False, episode_length=100).SerializeToString(),
        "label": pb.PreferenceLabel(run=RUN, query_id=1, choice=pb.PreferenceLabel.FIRST, source="fuzz",
                                    seq=1).SerializeToString(),
        "query": query.SerializeToString(),
        "policy": pb.PolicySnapshot(run=RUN, version=1, env_steps=0, weights=buf.getvalue(),
                                    task=TASK).SerializeToString(),
        "control": pb.Control(run=RUN, granted_steps={"actor-0": 500}, incarnation=1).SerializeToString(),
    }, legacy


# ---- mutations ------------------------------------------------------------------------------------
def _bitflip(rng: random.Random, b: bytes) -> bytes:
    out = bytearray(b)
    for _ in range(rng.randint(1, 8)):
        pos = rng.randrange(len(out) * 8)
        out[pos // 8] ^= 1 << (pos % 8)
    return bytes(out)


BYTE_MUTATIONS: dict[str, Callable[[random.Random, bytes], bytes]] = {
    "bitflip": _bitflip,
    "truncate": lambda rng, b: b[:rng.randrange(len(b))],
    "junk_appended": lambda rng, b: b + rng.randbytes(rng.randint(1, 64)),
    "random_bytes": lambda rng, b: rng.randbytes(rng.randint(1, 512)),
    "empty": lambda rng, b: b"",
}


BLOCKS = [("steps", "f32"), ("steps", "flags"), ("physics", "f64")]  # a Segment's packed blocks (sub-message, field)


SIZE_FIELDS = [("steps", "length"), ("steps", "obs_dim"), ("steps", "act_dim"), ("physics", "nq"), ("physics", "nv"),
               ("physics", "nmocap"), ("physics", "nbody"), ("physics", "nsite")]


def _mutate_segment(rng: random.Random, m, kind: str, legacy_template: bytes) -> None:
    import numpy as np

    sub, field = rng.choice(BLOCKS)
    holder = getattr(m, sub)
    if kind == "wrong_run":
        m.run = "other-run"
    elif kind == "wrong_task":
        m.task = "hammer-v3"
    elif kind == "no_actor":
        m.actor = ""
    elif kind == "wrong_size":  # a block some bytes short or long of what its sizes say
        data, k = getattr(holder, field), rng.randint(1, 9)
        setattr(holder, field, data[:-k] if rng.random() < 0.5 else data + rng.randbytes(k))
    elif kind == "huge_sizes":
        sm, sf = rng.choice(SIZE_FIELDS)
        setattr(getattr(m, sm), sf, rng.choice([2**31, 2**32 - 1, 10**9]))
    elif kind == "size_mismatch":
        sm, sf = rng.choice(SIZE_FIELDS)
        h = getattr(m, sm)
        setattr(h, sf, max(0, getattr(h, sf) + rng.choice([-1, 1])))
    elif kind in ("nan", "inf"):
        sub, field = rng.choice([("steps", "f32"), ("physics", "f64")])
        holder, dt = getattr(m, sub), ("<f4" if field == "f32" else "<f8")
        v = np.frombuffer(getattr(holder, field), dtype=dt).copy()
        v[rng.randrange(v.size)] = math.nan if kind == "nan" else rng.choice([math.inf, -math.inf])
        setattr(holder, field, v.tobytes())
    elif kind == "actions_out_of_range":
        st = m.steps
        v = np.frombuffer(st.f32, dtype="<f4").copy()
        first = (st.length + 1) * st.obs_dim  # actions follow obs in the block
        v[first + rng.randrange(st.length * st.act_dim)] = rng.choice([5.0, -3.0, 1e30])
        st.f32 = v.tobytes()
    elif kind == "bad_flag":
        b = bytearray(m.steps.flags)
        b[rng.randrange(len(b))] = rng.randint(2, 255)
        m.steps.flags = bytes(b)
    elif kind == "too_long":
        m.seq = 2**63
    elif kind in ("legacy_layout", "legacy_wrong_dtype"):  # earlier senders' one-Array-per-field layout
        m.Clear()
        m.ParseFromString(legacy_template)
        if kind == "legacy_wrong_dtype":
            p = m.physics
            arr = rng.choice([m.obs, m.actions, m.rewards, m.successes, m.terminals, p.qpos, p.qvel, p.body_pos])
            arr.dtype = rng.choice(["<f2", ">f4", "O", "<U4", "", "<c8", "<f8" if arr.dtype == "<f4" else "<f4"])


SEGMENT_KINDS = ["wrong_run", "wrong_task", "no_actor", "wrong_size", "huge_sizes", "size_mismatch", "nan", "inf",
                 "actions_out_of_range", "bad_flag", "too_long", "legacy_layout", "legacy_wrong_dtype"]


def structured(rng: random.Random, kind: str, payload: bytes, legacy: dict[str, bytes]) -> tuple[str, bytes]:
    from services.bus import trend_pb2 as pb

    cls = {"segment": pb.Segment, "eval": pb.EvalReport, "label": pb.PreferenceLabel, "query": pb.PreferenceQuery,
           "policy": pb.PolicySnapshot, "control": pb.Control}[kind]
    m = cls()
    m.ParseFromString(payload)
    if kind == "segment":
        how = rng.choice(SEGMENT_KINDS)
        _mutate_segment(rng, m, how, legacy["seg0"])
    elif kind == "query":
        how = rng.choice(SEGMENT_KINDS + ["query_wrong_run", "huge_id"])
        if how == "query_wrong_run":
            m.run = "other-run"
        elif how == "huge_id":
            m.id = 2**64 - 1
        else:
            side = rng.choice(["seg0", "seg1"])
            _mutate_segment(rng, getattr(m, side), how, legacy[side])
    elif kind == "eval":
        how = rng.choice(["wrong_run", "nan", "inf", "huge_steps"])
        if how == "wrong_run":
            m.run = "other-run"
        elif how == "nan":
            m.episode_return = math.nan
        elif how == "inf":
            m.episode_return = math.inf
        else:
            m.policy_env_steps, m.policy_version = 2**64 - 1, 2**64 - 1
    elif kind == "label":
        how = rng.choice(["wrong_run", "unknown_choice", "unspecified_choice", "huge_ids"])
        if how == "wrong_run":
            m.run = "other-run"
        elif how == "unknown_choice":
            m.choice = rng.randint(5, 2**31 - 1)
        elif how == "unspecified_choice":
            m.choice = 0
        else:
            m.query_id, m.seq = rng.choice([(2**64 - 1, 1), (7, 2**64 - 1)])
    elif kind == "policy":
        how = rng.choice(["wrong_run", "garbage_weights", "truncated_weights", "other_network", "huge_version"])
        if how == "wrong_run":
            m.run = "other-run"
        elif how == "huge_version":  # valid weights under a version no count reaches: must not pin the actor
            m.version = rng.choice([2**53 + 1, 2**63, 2**64 - 1])
            return how, m.SerializeToString()
        elif how == "garbage_weights":
            m.weights = rng.randbytes(rng.randint(0, 4096))
        elif how == "truncated_weights":
            m.weights = m.weights[:rng.randrange(len(m.weights))]
        else:
            import torch

            buf = io.BytesIO()
            torch.save({"layer.weight": torch.zeros(3, 3)}, buf)
            m.weights = buf.getvalue()
        m.version = 2  # newer than the template, so an actor does consider it
    else:  # control
        how = rng.choice(["wrong_run", "huge_grant", "new_incarnation", "unknown_actor"])
        if how == "wrong_run":
            m.run = "other-run"
        elif how == "huge_grant":
            m.granted_steps["actor-0"] = 2**64 - 1
        elif how == "new_incarnation":
            m.incarnation = rng.randint(0, 2**64 - 1)
            m.received_steps["actor-0"] = rng.randint(0, 2**64 - 1)
        else:
            m.granted_steps[rng.randbytes(8).hex()] = 1
    return how, m.SerializeToString()


# ---- the receivers' own checks ---------------------------------------------------------------------
def judge(kind: str, payload: bytes, cfg) -> str | None:
    """Why the receiving service would drop this (its reason, as it counts it), or None if it would
    accept it: the same codec calls and checks it makes."""
    from services.bus import trend_pb2 as pb
    from services.bus.codec import MAX_ID, BadMessage, check_count, decode_segment, label_to_y, parse

    try:
        if kind == "segment":
            seg = decode_segment(parse(pb.Segment, payload), RUN, OBS_DIM, ACT_DIM, task=TASK, physics=False)
            return None if seg.length <= SEG_LEN else "bad_shape"
        if kind == "eval":
            ev = parse(pb.EvalReport, payload)
            if ev.run != RUN:
                return "wrong_run"
            if not math.isfinite(ev.episode_return):
                return "non_finite"
            check_count(ev.policy_env_steps, "policy_env_steps")
            check_count(ev.policy_version, "policy_version")
            return None
        if kind == "label":
            lab = parse(pb.PreferenceLabel, payload)
            if lab.run != RUN:
                return "wrong_run"
            label_to_y(lab)
            return None
        if kind == "query":
            q = parse(pb.PreferenceQuery, payload)
            if q.run != RUN:
                return "wrong_run"
            if q.task != TASK:
                return "wrong_task"
            check_count(q.id, "query id", MAX_ID)
            decode_segment(q.seg0, RUN)
            decode_segment(q.seg1, RUN)
            return None
        if kind == "policy":
            import torch

            from trend_core.sac import Actor as PolicyNet

            snap = parse(pb.PolicySnapshot, payload)
            if snap.run != RUN:
                return "wrong_run"
            check_count(snap.version, "policy version")
            check_count(snap.env_steps, "policy env_steps")
            sc = cfg.sac
            net = PolicyNet(OBS_DIM, ACT_DIM, sc.hidden, sc.layers, sc.log_std_min, sc.log_std_max)
            try:
                state = torch.load(io.BytesIO(snap.weights), weights_only=True)
                net.load_state_dict(state)
            except Exception as e:  # noqa: BLE001 (what the actor counts as bad_weights)
                return f"bad_weights:{type(e).__name__}"
            return None if all(bool(torch.isfinite(v).all()) for v in state.values()) else "non_finite"
        return None if parse(pb.Control, payload).run == RUN else "wrong_run"
    except BadMessage as e:
        return e.reason


def is_stop(payload: bytes) -> bool:
    """A mutant that is a valid stop for our run would end the actor legitimately: not sent."""
    from services.bus import trend_pb2 as pb

    c = pb.Control()
    try:
        c.ParseFromString(payload)
    except Exception:  # noqa: BLE001
        return False
    return c.run == RUN and c.stop


# ---- the run ---------------------------------------------------------------------------------------
def read_status(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def wait_for(cond: Callable[[], object], timeout: float, what: str) -> object:
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.2)
    raise TimeoutError(f"timed out after {timeout}s waiting for {what}")


def drop_counts(learner: dict, labeller: dict) -> dict[str, int | None]:
    d, c = learner.get("dropped", {}), labeller.get("counters", {})

    def total(counts: dict, prefix: str) -> int:
        return sum(v for k, v in counts.items() if k.startswith(prefix))

    return {"segment": total(d, "segment:"), "eval": total(d, "eval:"), "label": total(d, "label:"),
            "query": total(c, "query:"), "policy": None, "control": None}


def reasons(learner: dict, labeller: dict) -> Counter:
    """Every drop reason of the learner and the labeller, as ``kind:reason``."""
    return Counter(learner.get("dropped", {})) + \
        Counter({k: v for k, v in labeller.get("counters", {}).items() if k.startswith("query:")})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="25 mutants a message type (< 1 minute)")
    ap.add_argument("--n", type=int, default=200, help="mutants per message type")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", help="keep the run folder here (default: a temporary one)")
    args = ap.parse_args()
    n = 25 if args.quick else args.n
    t_start = time.time()

    import zenoh

    from services.bus import trend_pb2 as pb
    from services.bus.keys import Keys
    from services.bus.session import open_session
    from services.config import BusConfig, load_service_config

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="trend-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    conf = work / "fuzz.toml"
    conf.write_text(CONFIG)
    cfg = load_service_config(conf, environ={})
    keys = Keys(RUN)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus_env = {"TREND_BUS__MODE": "client", "TREND_BUS__CONNECT": json.dumps([endpoint])}
    run_dir = work / "run"
    procs = {"router": spawn_cli(["router", "--listen", endpoint], log=work / "router.log")}
    time.sleep(0.5)
    for role in ("learner", "labeller", "actor"):
        procs[role] = spawn_cli([role, "-c", str(conf), "--run-dir", str(run_dir)], env=bus_env,
                                log=work / f"{role}.log")
    session = open_session(BusConfig(mode="client", connect=[endpoint]))
    labels: queue.Queue[int] = queue.Queue()

    def on_label(sample) -> None:  # our own mutated labels pass by here too
        m = pb.PreferenceLabel()
        try:
            m.ParseFromString(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            return
        labels.put(m.query_id)

    label_sub = session.declare_subscriber(keys.label_stream, on_label)
    learner_status, labeller_status = run_dir / "status.json", run_dir / "labeller" / "status.json"
    result: dict = {"bench": "fuzz", "quick": args.quick, "seed": args.seed, "per_type": n}
    ok = True
    try:
        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_all, timeout=1.0)
                    if r.ok is not None}

        want = {keys.alive("learner", "learner"), keys.alive("labeller", "labeller"), keys.alive("explore", "actor-0")}
        wait_for(lambda: want <= alive(), 120, "every service's liveliness token")
        wait_for(lambda: read_status(learner_status).get("received", {}).get("actor-0"), 120,
                 "the actor's first segments at the learner")
        wait_for(lambda: read_status(labeller_status), 30, "the labeller's status")
        before = drop_counts(read_status(learner_status), read_status(labeller_status))
        received_before = dict(read_status(learner_status).get("received", {}))
        reasons_before = reasons(read_status(learner_status), read_status(labeller_status))
        rng = random.Random(args.seed)
        base, legacy = templates(cfg)
        sent, valid, how_counts, predicted, skipped = Counter(), Counter(), Counter(), Counter(), 0
        put_keys = {"segment": lambda i: keys.segment("fuzz"), "eval": lambda i: keys.eval("fuzz"),
                    "label": keys.label, "query": keys.query, "policy": lambda i: keys.policy,
                    "control": lambda i: keys.control}
        for kind in TYPES:
            for i in range(n):
                if rng.random() < 0.5:
                    how = rng.choice(sorted(BYTE_MUTATIONS))
                    payload = BYTE_MUTATIONS[how](rng, base[kind])
                else:
                    how, payload = structured(rng, kind, base[kind], legacy)
                if kind == "control" and is_stop(payload):
                    skipped += 1
                    continue
                sent[kind] += 1
                how_counts[f"{kind}:{how}"] += 1
                reason = judge(kind, payload, cfg)
                valid[kind] += reason is None
                predicted[f"{kind}:{reason}"] += reason is not None
                session.put(put_keys[kind](10_000 + i), payload, congestion_control=zenoh.CongestionControl.BLOCK)

        # The receivers have judged everything once their counters stop moving.
        def settled() -> dict | None:
            a = drop_counts(read_status(learner_status), read_status(labeller_status))
            time.sleep(1.5)
            b = drop_counts(read_status(learner_status), read_status(labeller_status))
            return b if a == b else None

        after = wait_for(settled, 30, "the drop counters to settle")
        dropped = {k: (after[k] - before[k]) if after[k] is not None else None for k in TYPES}
        accepted = {k: (sent[k] - dropped[k]) if dropped[k] is not None else None for k in TYPES}
        # Segments can be counted where they land: the learner's steps per actor id other than the real one.
        received = read_status(learner_status).get("received", {})
        accepted["segment"] = sum(v - received_before.get(a, 0) for a, v in received.items() if a != "actor-0") \
            // SEG_LEN

        # Still doing their jobs: the actor's segments still reach the learner; the labeller labels.
        steps = read_status(learner_status).get("received", {}).get("actor-0", 0)
        actor_ok = bool(wait_for(lambda: read_status(learner_status).get("received", {}).get("actor-0", 0) > steps,
                                 60, "new segments from the actor"))
        probe = pb.PreferenceQuery()
        probe.ParseFromString(base["query"])
        probe.id = 999_999
        session.put(keys.query(probe.id), probe.SerializeToString())

        def labelled() -> bool:
            while not labels.empty():
                if labels.get_nowait() == probe.id:
                    return True
            return False

        labeller_ok = bool(wait_for(labelled, 60, "the labeller to label a fresh query"))
        crashed = {name: p.returncode for name, p in procs.items() if p.poll() is not None}
        result.update({
            "sent": dict(sent), "valid": dict(valid), "dropped": dropped,
            "accepted": accepted,
            # Neither dropped nor accepted: lost between the wire and the receiver's checks.
            "unaccounted": {k: sent[k] - dropped[k] - accepted[k] for k in TYPES if dropped[k] is not None},
            "skipped_valid_stops": skipped, "mutations": dict(sorted(how_counts.items())),
            # The receivers' reasons next to ours for the same mutants (the actor's are not exported).
            "drop_reasons": dict(sorted((reasons(read_status(learner_status), read_status(labeller_status))
                                         - reasons_before).items())),
            "predicted_reasons": dict(sorted((k, v) for k, v in predicted.items() if v)),
            "crashes": len(crashed), "crashed": crashed, "still_working": {"actor_to_learner": actor_ok,
                                                                            "labeller": labeller_ok},
            "alive_tokens": sorted(alive()),
        })
        ok = not crashed and actor_ok and labeller_ok
    except TimeoutError as e:
        result.update({"error": str(e), "crashed": {k: p.returncode for k, p in procs.items() if p.poll() is not None}})
        result["crashes"] = len(result["crashed"])
        ok = False
    finally:
        label_sub.undeclare()
        session.close()
        for name in ("actor", "labeller", "learner", "router"):
            p = procs[name]
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except Exception:  # noqa: BLE001
                    p.kill()
    result["wall_s"] = round(time.time() - t_start, 1)
    result["logs"] = str(work)
    emit(result)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
