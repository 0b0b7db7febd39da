"""The wrong-token throttle's window and memory bound, on a fake clock (its HTTP behaviour is in
tests/test_http_hardening.py)."""

from services.labeller.throttle import FailureThrottle


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_the_block_lifts_when_the_oldest_counted_failure_leaves_the_window():
    clock = Clock()
    th = FailureThrottle(max_failures=3, window_s=10, clock=clock)
    for dt in (0, 4, 4):  # failures at t = 0, 4, 8
        clock.t += dt
        assert th.retry_after("a") is None
        th.failed("a")
    assert th.retry_after("a") == 2  # the failure at t=0 leaves the window at t=10
    assert th.retry_after("b") is None
    clock.t += 2.0
    assert th.retry_after("a") is None
    th.failed("a")  # back to three within the window (t = 4, 8, 10)
    assert th.retry_after("a") == 4


def test_failures_spread_wider_than_the_window_never_block():
    clock = Clock()
    th = FailureThrottle(max_failures=2, window_s=5, clock=clock)
    for _ in range(20):
        th.failed("a")
        clock.t += 5.0
        assert th.retry_after("a") is None


def test_memory_stays_bounded_whatever_the_number_of_addresses():
    clock = Clock()
    th = FailureThrottle(max_failures=1, window_s=60, clock=clock, max_clients=100)
    for i in range(10_000):
        th.failed(f"10.0.{i // 256}.{i % 256}")
    assert len(th._failures) == 100
    assert th.retry_after("10.0.39.15") is not None  # the most recent stay tracked (i = 9999)
