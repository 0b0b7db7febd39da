"""Transport: segments over our bus against raw Zenoh pub/sub of the same bytes.

Two processes on loopback. Raw: the publisher puts pre-serialised segment bytes, the subscriber
takes each payload's bytes. Ours: the publisher encodes each segment (physics included), the
subscriber receives as the learner does (a callback on Zenoh's thread into its inbox) and parses and
fully validates each payload back into a Segment (dtype, shape, finite values, ranges) — the work
the learner does per segment. Rate = segments/s at the subscriber; every run uses BLOCK congestion
control so nothing is dropped.

The publisher encodes as the actor does, from its recorder, through the compiled writer where it
builds (`services/bus/native/segment_write.c`); the subscriber receives through the learner's
inbox (`services.bus.session.Inbox`) and decodes as the learner does, through the compiled segment
scan where it builds (`services/bus/native/segment_scan.c`). Interleaved with it, the same bus with
neither compiled part (protobuf's encoder, the Python decoder: ``"ratio_python"``, what they change
end to end, in the same run).

Two raw baselines, interleaved with ours: Zenoh's own FIFO channel drained with recv/try_recv (no
Python on Zenoh's thread; the fastest raw subscriber measured here, and the one ``"ratio"`` is
against), and our inbox without the codec (``"ratio_callback"``: what the codec alone costs, the
receive path held equal).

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


class _BenchEnv:
    """The state rows and placement an actor's recorder takes from its env, of a Meta-World arm's
    sizes (nq 17, nv 16, one mocap body; 40 bodies, 12 sites), filled from ``rng``."""

    state_layout, state_size = (17, 16, 1), 17 + 16 + 7

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def capture_into(self, row: np.ndarray) -> None:
        row[:] = self.rng.standard_normal(len(row))

    def placement(self):
        from trend_core.envs import Placement

        return Placement(self.rng.standard_normal((40, 3)), self.rng.standard_normal((12, 3)))


def make_recorder(rng: np.random.Generator):
    """A 50-step segment of Button-Press's sizes (obs 39, action 4) in an actor's recorder, physics
    captured: what an actor holds when it sends a segment."""
    from trend_core.segments import SegmentRecorder

    h, env = 50, _BenchEnv(rng)
    rec = SegmentRecorder(h)
    rec.start(rng.standard_normal(39).astype(np.float32), env)
    for _ in range(h):
        rec.record(rng.uniform(-1, 1, 4), rng.standard_normal(39), rng.random(), False, env)
    return rec


def make_segment(rng: np.random.Generator):
    """The same as a Segment object (``trend_core.segments``), physics split into its fields."""
    return make_recorder(rng).emit("a0", 0, 0)


def encoded(rng: np.random.Generator, seq: int = 0) -> bytes:
    from services.bus.segment_write import SegmentWriter

    return SegmentWriter("bench", "a0", "hammer-v3").write(make_recorder(rng), 0, 0, seq)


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


def subscriber(endpoint: str, n: int, decode: bool, native: bool | None, ready, result) -> None:
    import zenoh

    from services.bus.codec import DECODE_BATCH, BadMessage, DropCounter, decode_segments
    from services.bus.session import Inbox, zenoh_config
    from services.config import BusConfig
    from services.heap import keep_freed_heap

    if decode:
        keep_freed_heap()  # as the learner service does
    drops = DropCounter()
    with zenoh.open(zenoh_config(BusConfig(listen=[endpoint]))) as s:
        inbox = Inbox(s, "bench/seg/*", drops, maxsize=n + 1)  # the learner's receive path, unbounded here
        ready.set()
        got, t0 = 0, None
        while got < n:
            first = inbox.get(timeout=60)  # as the learner drains its inbox: what has arrived, up to 200 at a time
            assert first is not None, "no segment for 60 s"
            if t0 is None:  # the clock starts at the first arrival
                t0 = time.perf_counter()
                batch = [first[1]]
            else:
                batch = [first[1], *(p for _k, p in inbox.drain(199))]
            if decode:  # exactly what the learner does with them (physics checked and forwarded, not decoded)
                for c in range(0, len(batch), DECODE_BATCH):
                    for _m, seg in decode_segments(batch[c:c + DECODE_BATCH], "bench", 39, 4, 50, native=native):
                        assert not isinstance(seg, BadMessage), seg
            got += len(batch)
        rate = (got - 1) / (time.perf_counter() - t0)
        result.put(rate if drops.total == 0 else f"the inbox dropped segments: {drops.snapshot()}")
        inbox.close()


def publisher(endpoint: str, n: int, encode: str | None) -> None:
    """Puts ``n`` segments: pre-serialised bytes (``encode`` None: raw), or each encoded as the actor
    does after its last step, from its recorder: "native" through the compiled writer
    (``SegmentWriter``, what `trend actor` runs where it builds), "protobuf" through protobuf."""
    import zenoh

    from services.bus.segment_write import SegmentWriter
    from services.bus.session import zenoh_config
    from services.config import BusConfig

    rec = make_recorder(np.random.default_rng(0))
    writer = SegmentWriter("bench", "a0", "hammer-v3", native=encode == "native")
    assert writer.native == (encode == "native"), "the compiled writer did not build"
    raw = writer.write(rec, 0, 0, 0)
    with zenoh.open(zenoh_config(BusConfig(connect=[endpoint]))) as s:
        pub = s.declare_publisher("bench/seg/a0", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)  # let the session connect before the clock starts
        for i in range(n):
            pub.put(writer.write(rec, 0, 0, i) if encode else raw)
        time.sleep(0.5)


def codec_costs(reps: int = 3000) -> tuple[int, dict[str, float]]:
    """The encoded segment's size in bytes and the seconds per segment of: encoding it as the actor
    does, from its recorder, through the compiled writer (``encode``; absent where it does not build)
    and through protobuf (``encode_protobuf``: ``rec.emit(...)``, ``encode_segment``, serialise);
    parsing and validating it one at a time (``decode_segment``), ``DECODE_BATCH`` at a time in Python
    (``decode_segments(..., native=False)``) and through the compiled scan (``native=True``, what the
    learner and the subscriber above run where it builds; absent where it does not). Decoding runs
    over the same 200 distinct payloads (as they arrive: not one message decoded again and again from
    cache); each figure the median of five timed passes after a warm-up, interleaved pass by pass."""
    from services.bus import trend_pb2 as pb
    from services.bus.codec import DECODE_BATCH, decode_segment, decode_segments, native_scan, parse
    from services.bus.segment_write import SegmentWriter, native_writer
    from services.heap import keep_freed_heap

    keep_freed_heap()  # as the learner service does (the decoders timed below run with it)
    rng = np.random.default_rng(0)
    rec = make_recorder(rng)
    raws = [encoded(rng, seq=i) for i in range(200)]
    writers = {"encode": SegmentWriter("bench", "a0", "hammer-v3"),
               "encode_protobuf": SegmentWriter("bench", "a0", "hammer-v3", native=False)}

    def encoder(w: SegmentWriter):
        def enc() -> None:
            for i in range(len(raws)):
                w.write(rec, 0, 0, i)
        return enc

    def dec() -> None:
        for raw in raws:
            decode_segment(parse(pb.Segment, raw), "bench", 39, 4, 50, physics=False)

    def dec_batch() -> None:
        for c in range(0, len(raws), DECODE_BATCH):
            decode_segments(raws[c:c + DECODE_BATCH], "bench", 39, 4, 50, native=False)

    def dec_native() -> None:
        for c in range(0, len(raws), DECODE_BATCH):
            decode_segments(raws[c:c + DECODE_BATCH], "bench", 39, 4, 50, native=True)

    fns = {"encode_protobuf": encoder(writers["encode_protobuf"]), "decode": dec, "decode_batch": dec_batch}
    if native_writer()[0] is not None:
        fns["encode"] = encoder(writers["encode"])
    if native_scan()[0] is not None:
        fns["decode_native"] = dec_native
    passes = max(1, reps // len(raws))
    timed: dict[str, list[float]] = {k: [] for k in fns}
    for f in fns.values():
        f()
    for _ in range(5):
        for k, f in fns.items():
            t = time.perf_counter()
            for _ in range(passes):
                f()
            timed[k].append((time.perf_counter() - t) / (passes * len(raws)))
    return len(raws[0]), {k: float(np.median(ts)) for k, ts in timed.items()}


def run(n: int, mode: str, port: int) -> float:
    """Segments/s at the subscriber: ``mode`` "ours" (the actor's encoder and the learner's decoder:
    the compiled writer and scan where they build), "ours_python" (protobuf's encoder and the Python
    decoder: the bus without either compiled part), "raw" (Zenoh's FIFO channel) or "raw_callback"
    (our receive path, no codec)."""
    ctx = mp.get_context("spawn")  # open Zenoh sessions after the fork, never before
    ready, result = ctx.Event(), ctx.Queue()
    ep = f"tcp/127.0.0.1:{port}"
    ours = mode.startswith("ours")
    decoder = False if mode == "ours_python" else None  # decode_segments(native=...)
    from services.bus.segment_write import native_writer

    compiled = mode == "ours" and native_writer()[0] is not None
    encoder = None if not ours else "native" if compiled else "protobuf"
    target, args = (fifo_subscriber, (ep, n)) if mode == "raw" else (subscriber, (ep, n, ours, decoder))
    sub = ctx.Process(target=target, args=(*args, ready, result))
    sub.start()
    ready.wait(30)
    pub = ctx.Process(target=publisher, args=(ep, n, encoder))
    pub.start()
    rate = result.get(timeout=300)
    pub.join()
    sub.join()
    if isinstance(rate, str):
        raise RuntimeError(rate)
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

    from services.bus.codec import native_scan
    from services.bus.segment_write import native_writer

    compiled = native_scan()[0] is not None or native_writer()[0] is not None
    raw, raw_cb, ours, ours_py = [], [], [], []
    for _ in range(reps):  # interleaved, so drift in machine load hits all alike
        raw.append(run(n, "raw", port()))
        raw_cb.append(run(n, "raw_callback", port()))
        ours.append(run(n, "ours", port()))
        if compiled:  # the bus without its compiled parts beside it: what they change, in the same run
            ours_py.append(run(n, "ours_python", port()))
    r, rc, o = float(np.median(raw)), float(np.median(raw_cb)), float(np.median(ours))
    size, cost = codec_costs(1000 if args.quick else 5000)
    enc_native, dec_native = cost.get("encode"), cost.get("decode_native")
    used = dec_native if dec_native is not None else cost["decode_batch"]  # what the subscriber ran
    decode_bound = (1 / r) / (1 / r + used)
    native = f", {dec_native * 1e6:.1f} us through the native scan" if dec_native is not None else " (no native scan)"
    enc = (f"{enc_native * 1e6:.1f} us through the native writer ({cost['encode_protobuf'] * 1e6:.1f} through "
           f"protobuf)" if enc_native is not None else f"{cost['encode_protobuf'] * 1e6:.1f} us (no native writer)")
    print(f"segment {size} bytes: raw zenoh {r:.0f} msg/s (FIFO channel; {rc:.0f} through our inbox), "
          f"our bus (encode + validate) {o:.0f} msg/s (ratio {o / r:.2f}; {o / rc:.2f} of raw through our inbox); "
          f"alone: encode {enc}, parse + validate {cost['decode'] * 1e6:.1f} us ({cost['decode_batch'] * 1e6:.1f} us "
          f"in Python batches of 16{native}), so decoding alone would allow {decode_bound:.2f} of raw")
    py_ratios = [b / a for a, b in zip(raw, ours_py, strict=False)]
    if compiled:
        print(f"our bus encoding through protobuf and decoding in Python: {np.median(ours_py):.0f} msg/s "
              f"(ratio {np.median(py_ratios):.2f})")
    us = {k: None if v is None else v * 1e6 for k, v in (("encode_us", enc_native), ("decode_native_us", dec_native))}
    emit({"bench": "transport", "segment_bytes": size, "raw_msgs_per_s": r, "raw_callback_msgs_per_s": rc,
          "bus_msgs_per_s": o, "ratio": o / r, "ratio_callback": o / rc,
          "ratios": [b / a for a, b in zip(raw, ours, strict=True)],
          "ratios_callback": [b / a for a, b in zip(raw_cb, ours, strict=True)], **us,
          "encode_protobuf_us": cost["encode_protobuf"] * 1e6, "native_writer": enc_native is not None,
          "decode_us": cost["decode"] * 1e6, "decode_batch_us": cost["decode_batch"] * 1e6,
          "native_scan": dec_native is not None, "decode_bound_ratio": decode_bound,
          "bus_python_msgs_per_s": float(np.median(ours_py)) if compiled else None,
          "ratio_python": float(np.median(py_ratios)) if compiled else None, "ratios_python": py_ratios,
          "segments": n, "repeats": reps})


if __name__ == "__main__":
    main()
