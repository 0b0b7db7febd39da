"""Transport: segments over our bus against raw Zenoh pub/sub of the same bytes.

Two processes on loopback. Raw: the publisher puts pre-serialised segment bytes, the subscriber
counts them. Ours: the publisher encodes each Segment (trend_core object -> protobuf, physics
included), the subscriber parses and fully validates it back into a Segment (dtype, shape,
finite values, ranges) — the work the learner does per segment. Rate = segments/s at the
subscriber; both runs use BLOCK congestion control so nothing is dropped.

    python bench/transport.py --quick
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np
from _common import emit


def make_segment(rng: np.random.Generator):
    from trend_core.segments import Segment, SegmentPhysics

    h = 50
    return Segment(
        obs=rng.standard_normal((h + 1, 39)).astype(np.float32), actions=rng.uniform(-1, 1, (h, 4)).astype(np.float32),
        rewards=rng.random(h).astype(np.float32), successes=np.zeros(h, bool), terminals=np.zeros(h, bool),
        actor="a0", physics=SegmentPhysics(
            qpos=rng.standard_normal((h + 1, 17)), qvel=rng.standard_normal((h + 1, 16)),
            mocap_pos=rng.standard_normal((h + 1, 1, 3)), mocap_quat=rng.standard_normal((h + 1, 1, 4)),
            body_pos=rng.standard_normal((40, 3)), site_pos=rng.standard_normal((12, 3))))


def subscriber(endpoint: str, n: int, decode: bool, ready, result) -> None:
    import queue

    import zenoh

    from services.bus import trend_pb2 as pb
    from services.bus.codec import decode_segment, parse
    from services.bus.session import zenoh_config
    from services.config import BusConfig
    q: queue.Queue = queue.Queue()
    with zenoh.open(zenoh_config(BusConfig(listen=[endpoint]))) as s:
        sub = s.declare_subscriber("bench/seg/*", lambda sample: q.put(sample.payload.to_bytes()))
        ready.set()
        got, t0 = 0, None
        while got < n:
            payload = q.get()
            if t0 is None:
                t0 = time.perf_counter()
            if decode:
                # exactly what the learner does with a segment (physics forwarded, not decoded)
                decode_segment(parse(pb.Segment, payload), "bench", 39, 4, 50, physics=False)
            got += 1
        result.put((n - 1) / (time.perf_counter() - t0))
        sub.undeclare()


def publisher(endpoint: str, n: int, encode: bool) -> None:
    import zenoh

    from services.bus.codec import encode_segment
    from services.bus.session import zenoh_config
    from services.config import BusConfig

    seg = make_segment(np.random.default_rng(0))
    raw = encode_segment(seg, "bench", "hammer-v3").SerializeToString()
    with zenoh.open(zenoh_config(BusConfig(connect=[endpoint]))) as s:
        pub = s.declare_publisher("bench/seg/a0", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)  # let the session connect before the clock starts
        for i in range(n):
            pub.put(encode_segment(seg, "bench", "hammer-v3", seq=i).SerializeToString() if encode else raw)
        time.sleep(0.5)


def run(n: int, ours: bool, port: int) -> float:
    ctx = mp.get_context("spawn")  # open Zenoh sessions after the fork, never before
    ready, result = ctx.Event(), ctx.Queue()
    ep = f"tcp/127.0.0.1:{port}"
    sub = ctx.Process(target=subscriber, args=(ep, n, ours, ready, result))
    sub.start()
    ready.wait(30)
    pub = ctx.Process(target=publisher, args=(ep, n, ours))
    pub.start()
    rate = result.get(timeout=300)
    pub.join()
    sub.join()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--segments", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    n = 3000 if args.quick else args.segments
    reps = 1 if args.quick else args.repeats
    import socket

    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    raw, ours = [], []
    for _ in range(reps):  # interleaved, so drift in machine load hits both alike
        raw.append(run(n, False, port()))
        ours.append(run(n, True, port()))
    size = len(__import__("services.bus.codec", fromlist=["x"]).encode_segment(
        make_segment(np.random.default_rng(0)), "bench", "hammer-v3").SerializeToString())
    r, o = float(np.median(raw)), float(np.median(ours))
    print(f"segment {size} bytes: raw zenoh {r:.0f} msg/s, our bus (encode + validate) {o:.0f} msg/s")
    emit({"bench": "transport", "segment_bytes": size, "raw_msgs_per_s": r, "bus_msgs_per_s": o, "ratio": o / r,
          "segments": n, "repeats": reps})


if __name__ == "__main__":
    main()
