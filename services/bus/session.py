"""Opening a Zenoh session from config, and the hand-off from Zenoh callbacks to our loops.

Zenoh runs callbacks on its own threads: they must never block and never call Zenoh. Each
subscription here only pushes the raw bytes into a bounded queue that the service drains.
"""

from __future__ import annotations

import json
import queue
from pathlib import Path

import zenoh

from services.bus.codec import DropCounter
from services.config import BusConfig


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(Path(bus.zenoh_config))) if bus.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(bus.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    if bus.listen:
        conf.insert_json5("listen/endpoints", json.dumps(bus.listen))
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
        # Keep retrying a peer that is not up yet or restarts (learner/labeller restarts).
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def open_session(bus: BusConfig) -> zenoh.Session:
    return zenoh.open(zenoh_config(bus))


class Inbox:
    """A bounded queue fed by a Zenoh subscriber. When full, the newest sample is dropped and
    counted (``inbox_full``) rather than blocking Zenoh's thread."""

    def __init__(self, session: zenoh.Session, key: str, drops: DropCounter, maxsize: int = 10_000):
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self.drops = drops
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.q.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.drops.add("inbox_full")

    def drain(self, max_items: int = 1_000_000) -> list[tuple[str, bytes]]:
        out = []
        while len(out) < max_items:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                break
        return out

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self.sub.undeclare()
