"""The services' inbox (``services.bus.session.Inbox``) over real Zenoh sessions on loopback: every
sample arrives once and in order, a full inbox drops the newest and counts it, ``get`` wakes on a
sample that arrives while it waits and gives up at its timeout, and an item put back is taken first."""

from __future__ import annotations

import threading
import time

import pytest

from services.bus.codec import DropCounter
from services.bus.session import Inbox, open_session
from services.config import BusConfig
from tests.human_helpers import free_port


@pytest.fixture
def pair():
    port = free_port()
    rx = open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    tx = open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    yield rx, tx
    tx.close()
    rx.close()


def wait_until(cond, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def connected(tx, inbox: Inbox, key: str) -> None:
    """Puts probes until the inbox sees one (the sessions need a moment to connect), then empties it."""
    pub = tx.declare_publisher(key)
    assert wait_until(lambda: (pub.put(b"probe"), len(inbox) > 0)[1], 20), "the sessions never connected"
    time.sleep(0.2)  # probes still in flight
    inbox.drain()
    pub.undeclare()


def test_every_sample_arrives_once_in_order_and_drain_takes_at_most_what_it_is_asked(pair):
    rx, tx = pair
    drops = DropCounter()
    inbox = Inbox(rx, "t/inbox/**", drops, maxsize=10_000)
    connected(tx, inbox, "t/inbox/probe")
    pub = tx.declare_publisher("t/inbox/a")
    for i in range(500):
        pub.put(str(i).encode())
    assert wait_until(lambda: len(inbox) == 500)
    first = inbox.drain(200)
    assert len(first) == 200 and len(inbox) == 300
    got = first + inbox.drain()
    assert [p for _k, p in got] == [str(i).encode() for i in range(500)]
    assert {k for k, _p in got} == {"t/inbox/a"}
    assert inbox.drain() == [] and drops.total == 0
    inbox.close()


def test_a_full_inbox_drops_the_newest_and_counts_them(pair):
    rx, tx = pair
    drops = DropCounter()
    inbox = Inbox(rx, "t/full/**", drops, maxsize=10)
    connected(tx, inbox, "t/full/probe")
    pub = tx.declare_publisher("t/full/a")
    for i in range(25):
        pub.put(str(i).encode())
    assert wait_until(lambda: drops.total == 15)
    assert [p for _k, p in inbox.drain()] == [str(i).encode() for i in range(10)]
    assert drops.snapshot() == {"inbox_full": 15}
    inbox.close()


def test_get_wakes_on_a_sample_that_arrives_while_it_waits_and_gives_up_at_its_timeout(pair):
    rx, tx = pair
    inbox = Inbox(rx, "t/get/**", DropCounter())
    connected(tx, inbox, "t/get/probe")
    t = time.monotonic()
    assert inbox.get(timeout=0.3) is None
    assert 0.25 <= time.monotonic() - t < 2.0
    pub = tx.declare_publisher("t/get/a")
    threading.Timer(0.5, lambda: pub.put(b"late")).start()
    t = time.monotonic()
    assert inbox.get(timeout=10) == ("t/get/a", b"late")
    assert time.monotonic() - t < 5.0  # woken by the sample, not by the timeout
    for i in range(3):
        pub.put(str(i).encode())
    assert wait_until(lambda: len(inbox) == 3)
    item = inbox.get(timeout=1)
    inbox.put_back(item)
    assert [p for _k, p in inbox.drain()] == [b"0", b"1", b"2"]  # the item put back is taken first
    inbox.close()
