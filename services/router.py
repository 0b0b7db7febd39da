"""``trend router``: a Zenoh router in a Python session (no zenohd needed), for compose and hosts."""

from __future__ import annotations

import signal
import threading

from services.bus.session import zenoh_config
from services.config import BusConfig


def serve_router(bus: BusConfig, listen: list[str] | None = None) -> int:
    import zenoh

    # A Zenoh config file (bus.zenoh_config, e.g. the TLS router) keeps its own endpoints unless overridden:
    # falling back to plain TCP there would open the port the file means to close.
    default = [] if bus.zenoh_config else ["tcp/0.0.0.0:7447"]
    conf = bus.model_copy(update={"mode": "router", "listen": listen or bus.listen or default})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(conf)):
        where = ", ".join(conf.listen) or f"the endpoints of {bus.zenoh_config}"
        print(f"trend router listening on {where}", flush=True)
        stop.wait()
    return 0
