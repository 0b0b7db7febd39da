"""When a reward round's labels are in: the round waiter. Pure (no bus, no learner): the service
tells it what happened and asks whether to train the reward now.

``sync`` (the scripted labeller, lockstep with `trend train`): SAC updates pause while a round is open;
the reward is trained when every query is answered or ``timeout_s`` has passed.
``async`` (people, a VLM): updates and actors never wait. Labels are trained on as they come: the
reward is retrained once ``retrain_labels`` new ones are in, once the oldest untrained one is
``retrain_after_s`` old, or when the open round is fully answered. The next round is asked on
schedule even if this one's labels are still out; those stay welcome.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

RoundMode = Literal["sync", "async"]


@dataclass
class OpenRound:
    opened: float  # time the queries went out
    asked_at: int  # env step they were asked at
    queries: int


class RoundWaiter:
    def __init__(self, mode: RoundMode, timeout_s: float, retrain_labels: int, retrain_after_s: float):
        self.mode, self.timeout_s = mode, timeout_s
        self.retrain_labels, self.retrain_after_s = retrain_labels, retrain_after_s
        self.round: OpenRound | None = None
        self.new_labels = 0  # usable labels not yet trained on (this round's and late ones)
        self.first_new_at: float | None = None
        self.retry_at = 0.0

    @property
    def is_open(self) -> bool:
        return self.round is not None

    def blocks_updates(self) -> bool:
        return self.mode == "sync" and self.round is not None

    def may_open(self, now: float) -> bool:
        """A new round may be asked: sync waits for the open one to close; async does not."""
        return now >= self.retry_at and (self.mode == "async" or self.round is None)

    def open(self, now: float, asked_at: int, queries: int) -> None:
        self.round = OpenRound(now, asked_at, queries)

    def label(self, now: float) -> None:
        """A usable label was added to the learner's preferences (for this round or a late one)."""
        self.new_labels += 1
        if self.first_new_at is None:
            self.first_new_at = now

    def should_train(self, now: float, pending: int) -> bool:
        """Train the reward now? ``pending``: the open round's queries still unanswered."""
        if self.mode == "sync":
            return self.round is not None and (pending == 0 or now >= self.round.opened + self.timeout_s)
        if self.new_labels == 0:
            return False
        return (self.new_labels >= self.retrain_labels or (self.round is not None and pending == 0)
                or now - (self.first_new_at or now) >= self.retrain_after_s)

    def trained(self, now: float, pending: int) -> dict:
        """The reward was trained: what the round record says about the wait; the round closes when
        nothing of it is pending (async) or always (sync: the rest is abandoned)."""
        r = self.round
        out = {"asked_at": r.asked_at if r else None, "labels_new": self.new_labels,
               "wait_s": now - r.opened if r else 0.0}
        self.new_labels, self.first_new_at = 0, None
        if self.mode == "sync" or pending == 0:
            self.round = None
        return out

    def skipped(self, now: float, retry_s: float = 1.0) -> None:
        """A sync round closed with no label at all to learn from: ask again soon."""
        self.round = None
        self.retry_at = now + retry_s


def trains_in_background(setting: str, mode: RoundMode, first_round: bool) -> bool:
    """Whether a round trains on its own thread (learner.reward_training): never the first (nothing
    can update before it); "auto" does so only for async rounds, whose labels trickle in anyway."""
    return not first_round and (setting == "background" or (setting == "auto" and mode == "async"))
