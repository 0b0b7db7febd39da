"""``trend health``: is this role's process on the bus? (Docker healthchecks, operators.)"""

from __future__ import annotations

import time

from services.bus.keys import Keys
from services.bus.session import open_session
from services.config import ServiceConfig, resolve_actor_id


def check(cfg: ServiceConfig, role: str, timeout: float = 5.0) -> tuple[bool, str]:
    keys = Keys(cfg.run)
    ident = {"learner": "learner", "labeller": "labeller"}.get(role) or resolve_actor_id(cfg.actor.id)
    key = keys.alive(role, ident)
    bus = cfg.bus.model_copy(update={"listen": []})  # a probe never listens
    session = open_session(bus)
    try:
        deadline = time.time() + timeout
        while time.time() < deadline:
            if any(r.ok is not None for r in session.liveliness().get(key, timeout=min(2.0, timeout))):
                return True, f"healthy: {key} is alive"
            time.sleep(0.3)
        return False, f"unhealthy: no liveliness token {key} within {timeout}s"
    finally:
        session.close()
