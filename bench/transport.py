"""Transport: segments over our bus against raw Zenoh pub/sub of the same bytes.

Two processes on loopback. Raw: the publisher puts pre-serialised segment bytes, the subscriber
takes each payload's bytes. Ours: the publisher encodes each Segment (trend_core object -> protobuf,
physics included), the subscriber receives as the learner's inbox does (a callback on Zenoh's
thread into a queue) and parses and fully validates each payload back into a Segment (dtype, shape,
finite values, ranges) — the work the learner does per segment. Rate = segments/s at the
subscriber; every run uses BLOCK congestion control so nothing is dropped.

Two raw baselines, interleaved with ours: Zenoh's own FIFO channel drained with recv/try_recv (no
Python on Zenoh's thread; the fastest raw subscriber measured here, and the one ``"ratio"`` is
against), and the same callback-into-a-queue receive as ours (``"ratio_callback"``: what the codec
alone costs, the receive path held equal).

Beside the ratio: encoding and decoding a segment timed alone in this process (no Zenoh), and the
ratio the subscriber could reach if decoding were the only work it added to raw's per-message
time (its one Python thread does both): the part of the gap that the decode's own cost explains.
Like the learner, the subscriber takes what has arrived off its queue (up to 200) and checks it as
one batch (``decode_segments``), so the batches grow exactly when decoding falls behind.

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


def fifo_subscriber(endpoint: str, n: int, ready, result) -> None:
    """Raw Zenoh at its fastest here: samples wait in Zenoh's own channel, and this thread takes
    what has arrived (up to 200 at a time) and each payload's bytes."""
    import zenoh

    from services.bus.session import zenoh_config
    from services.config import BusConfig

    with zenoh.open(zenoh_config(BusConfig(listen=[endpoint]))) as s:
        sub = s.declare_subscriber("bench/seg/*", zenoh.handlers.FifoChannel(10_000))
        ready.set()
        got, t0 = 0, None
        while got < n:
            batch = [sub.recv().payload.to_bytes()]
            if t0 is None:  # the clock starts at the first arrival
                t0 = time.perf_counter()
            while len(batch) < 200 and (sample := sub.try_recv()) is not None:
                batch.append(sample.payload.to_bytes())
            got += len(batch)
        result.put((got - 1) / (time.perf_counter() - t0))
        sub.undeclare()


def subscriber(endpoint: str, n: int, decode: bool, ready, result) -> None:
    import queue

    import zenoh

    from services.bus.codec import DECODE_BATCH, BadMessage, decode_segments
    from services.bus.session import zenoh_config
    from services.config import BusConfig
    from services.heap import keep_freed_heap

    if decode:
        keep_freed_heap()  # as the learner service does
    q: queue.Queue = queue.Queue()
    with zenoh.open(zenoh_config(BusConfig(listen=[endpoint]))) as s:
        sub = s.declare_subscriber("bench/seg/*", lambda sample: q.put(sample.payload.to_bytes()))
        ready.set()
        got, t0 = 0, None
        while got < n:
            batch = [q.get()]  # as the learner drains its inbox: what has arrived, up to 200 at a time
            if t0 is None:  # the clock starts at the first arrival
                t0 = time.perf_counter()
            else:
                while len(batch) < 200:
                    try:
                        batch.append(q.get_nowait())
                    except queue.Empty:
                        break
            if decode:  # exactly what the learner does with them (physics checked and forwarded, not decoded)
                for c in range(0, len(batch), DECODE_BATCH):
                    for _m, seg in decode_segments(batch[c:c + DECODE_BATCH], "bench", 39, 4, 50):
                        assert not isinstance(seg, BadMessage), seg
            got += len(batch)
        result.put((got - 1) / (time.perf_counter() - t0))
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


def codec_costs(reps: int = 3000) -> tuple[int, float, float, float]:
    """The encoded segment's size in bytes, the seconds to encode it, and to parse and validate it one
    at a time (``decode_segment``) and ``DECODE_BATCH`` at a time (``decode_segments``, what the
    learner and the subscriber above run), each over the same 200 distinct payloads (as they arrive:
    not one message decoded again and again from cache), the median of five timed passes after a
    warm-up."""
    from services.bus import trend_pb2 as pb
    from services.bus.codec import DECODE_BATCH, decode_segment, decode_segments, encode_segment, parse
    from services.heap import keep_freed_heap

    keep_freed_heap()  # as the learner service does (both decoders timed below run with it)
    rng = np.random.default_rng(0)
    seg = make_segment(rng)
    raws = [encode_segment(make_segment(rng), "bench", "hammer-v3", seq=i).SerializeToString() for i in range(200)]

    def enc() -> None:
        for i in range(len(raws)):
            encode_segment(seg, "bench", "hammer-v3", seq=i).SerializeToString()

    def dec() -> None:
        for raw in raws:
            decode_segment(parse(pb.Segment, raw), "bench", 39, 4, 50, physics=False)

    def dec_batch() -> None:
        for c in range(0, len(raws), DECODE_BATCH):
            decode_segments(raws[c:c + DECODE_BATCH], "bench", 39, 4, 50)

    out = []
    passes = max(1, reps // len(raws))
    for f in (enc, dec, dec_batch):
        f()
        timed = []
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(passes):
                f()
            timed.append((time.perf_counter() - t) / (passes * len(raws)))
        out.append(float(np.median(timed)))
    return len(raws[0]), out[0], out[1], out[2]


def run(n: int, mode: str, port: int) -> float:
    """Segments/s at the subscriber: ``mode`` "ours", "raw" (Zenoh's FIFO channel) or
    "raw_callback" (our receive path, no codec)."""
    ctx = mp.get_context("spawn")  # open Zenoh sessions after the fork, never before
    ready, result = ctx.Event(), ctx.Queue()
    ep = f"tcp/127.0.0.1:{port}"
    ours = mode == "ours"
    target, args = (fifo_subscriber, (ep, n)) if mode == "raw" else (subscriber, (ep, n, ours))
    sub = ctx.Process(target=target, args=(*args, ready, result))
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

    raw, raw_cb, ours = [], [], []
    for _ in range(reps):  # interleaved, so drift in machine load hits all three alike
        raw.append(run(n, "raw", port()))
        raw_cb.append(run(n, "raw_callback", port()))
        ours.append(run(n, "ours", port()))
    r, rc, o = float(np.median(raw)), float(np.median(raw_cb)), float(np.median(ours))
    size, enc, dec, dec_batch = codec_costs(1000 if args.quick else 5000)
    decode_bound = (1 / r) / (1 / r + dec_batch)
    print(f"segment {size} bytes: raw zenoh {r:.0f} msg/s (FIFO channel; {rc:.0f} through a callback and a queue), "
          f"our bus (encode + validate) {o:.0f} msg/s (ratio {o / r:.2f}; {o / rc:.2f} of the callback raw); alone: "
          f"encode {enc * 1e6:.1f} us, parse + validate {dec * 1e6:.1f} us ({dec_batch * 1e6:.1f} us in batches of "
          f"16), so decoding alone would allow {decode_bound:.2f} of raw")
    emit({"bench": "transport", "segment_bytes": size, "raw_msgs_per_s": r, "raw_callback_msgs_per_s": rc,
          "bus_msgs_per_s": o, "ratio": o / r, "ratio_callback": o / rc,
          "ratios": [b / a for a, b in zip(raw, ours, strict=True)],
          "ratios_callback": [b / a for a, b in zip(raw_cb, ours, strict=True)], "encode_us": enc * 1e6,
          "decode_us": dec * 1e6, "decode_batch_us": dec_batch * 1e6, "decode_bound_ratio": decode_bound,
          "segments": n, "repeats": reps})


if __name__ == "__main__":
    main()
