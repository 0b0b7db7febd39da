"""``trend router``: a Zenoh router in a Python session (no zenohd needed), for compose and hosts."""

from __future__ import annotations

import signal
import threading

from services.bus.session import zenoh_config
from services.config import BusConfig


def serve_router(bus: BusConfig, listen: list[str] | None = None) -> int:
    import zenoh

    conf = bus.model_copy(update={"mode": "router", "listen": listen or bus.listen or ["tcp/0.0.0.0:7447"]})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(conf)):
        print(f"trend router listening on {', '.join(conf.listen)}", flush=True)
        stop.wait()
    return 0
