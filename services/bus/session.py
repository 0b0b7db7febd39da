"""Opening a Zenoh session from config, and the hand-off from Zenoh callbacks to our loops.

Zenoh runs callbacks on its own threads: they must never block and never call Zenoh. Each
subscription here only pushes the raw bytes into a bounded queue that the service drains.
"""

from __future__ import annotations

import collections
import json
import threading
import time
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
    counted (``inbox_full``) rather than blocking Zenoh's thread.

    A deque, not a ``queue.Queue``: Zenoh's thread runs the callback once per sample, and a
    ``Queue.put`` takes a lock and notifies a condition every time, while a deque's append is atomic
    under the GIL; the waiting side is woken through an event that is set only when it is clear (a
    reader that finds the deque empty clears it, then looks again before it waits, so no sample is
    missed). (Draining Zenoh's own FIFO channel in the service thread instead measured no faster
    on the transport benchmark: `bench/results/transport_native_write_quiet.txt`.)"""

    def __init__(self, session: zenoh.Session, key: str, drops: DropCounter, maxsize: int = 10_000):
        self.maxsize = maxsize
        self.drops = drops
        self._items: collections.deque[tuple[str, bytes]] = collections.deque()
        self._ready = threading.Event()
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if len(self._items) >= self.maxsize:
            self.drops.add("inbox_full")
            return
        self._items.append((str(sample.key_expr), sample.payload.to_bytes()))
        if not self._ready.is_set():
            self._ready.set()

    def __len__(self) -> int:
        return len(self._items)

    def drain(self, max_items: int = 1_000_000) -> list[tuple[str, bytes]]:
        items, out = self._items, []
        n = min(max_items, len(items))  # only this thread takes items: n of them are there
        pop = items.popleft
        for _ in range(n):
            out.append(pop())
        return out

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        """The oldest item, waiting up to ``timeout`` s for one; None if none came."""
        deadline = time.monotonic() + timeout
        while True:
            if self._items:
                return self._items.popleft()
            self._ready.clear()
            if self._items:  # arrived between the look and the clear
                continue
            left = deadline - time.monotonic()
            if left <= 0 or not self._ready.wait(left):
                return self._items.popleft() if self._items else None

    def put_back(self, item: tuple[str, bytes]) -> None:
        """Returns an item taken with ``get`` to the front, to be taken first again."""
        self._items.appendleft(item)
        self._ready.set()

    def close(self) -> None:
        self.sub.undeclare()
