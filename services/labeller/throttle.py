"""Slowing down token guessing on the labelling API: a client that sent too many wrong tokens within
a window gets HTTP 429 for every token-bearing request until the window has passed.

It blocks that client's correct tokens too: answering a right guess while refusing wrong ones would
still tell a guesser which token works. Other clients are untouched. Clients are told apart by the
TCP peer address, so behind a reverse proxy every annotator shares the proxy's (README).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable


class FailureThrottle:
    def __init__(self, max_failures: int, window_s: float, clock: Callable[[], float] = time.monotonic,
                 max_clients: int = 10_000):
        self.max_failures, self.window_s, self.clock = max_failures, window_s, clock
        self.max_clients = max_clients  # bounded memory whatever the number of addresses guessing
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._lock = threading.Lock()  # FastAPI runs sync dependencies on a thread pool

    def _recent(self, client: str, now: float) -> deque[float] | None:
        times = self._failures.get(client)
        if times is None:
            return None
        while times and times[0] <= now - self.window_s:
            times.popleft()
        if not times:
            del self._failures[client]
            return None
        return times

    def retry_after(self, client: str) -> int | None:
        """Seconds until this client may try again (at least 1), or None when it is not throttled."""
        with self._lock:
            now = self.clock()
            times = self._recent(client, now)
            if times is None or len(times) < self.max_failures:
                return None
            return max(1, math.ceil(times[-self.max_failures] + self.window_s - now))

    def failed(self, client: str) -> None:
        with self._lock:
            now = self.clock()
            times = self._recent(client, now)
            if times is None:
                times = self._failures[client] = deque(maxlen=self.max_failures)
            times.append(now)
            self._failures.move_to_end(client)
            while len(self._failures) > self.max_clients:
                self._failures.popitem(last=False)  # the client that failed longest ago
