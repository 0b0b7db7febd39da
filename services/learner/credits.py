"""The learner's rate limiter (after Reverb's): env-step credits for the actors, so that together they
never run more than ``slack`` steps ahead of what the update ratio has paid for. Pure: no bus."""

from __future__ import annotations

import math


class CreditLimiter:
    def __init__(self, seed_steps: int, updates_per_step: float, slack: int, total_steps: int, segment_length: int):
        self.seed_steps, self.ratio, self.slack = seed_steps, updates_per_step, slack
        self.total_steps, self.segment_length = total_steps, segment_length

    def allowed(self, received: int, updates: int, learning: bool, start: int | None = None) -> int:
        """Env steps all actors together may have taken. ``start``: the step learning started from
        (the schedule's: where the first round was asked); ``learning``: a reward exists.
        Learning: ``start`` plus the steps the updates so far pay for, plus the slack. First round
        asked, its labels not in: ``start`` plus the slack (`trend train` would take those steps on
        the new reward; they are owed updates). No round asked yet: exactly the seed steps, so the
        first round is asked where `trend train` asks it even when the labeller comes late."""
        if learning:
            allowed = (self.seed_steps if start is None else start) + int(updates / self.ratio) + self.slack
        elif start is not None:
            allowed = start + self.slack
        else:
            allowed = self.seed_steps
        return min(allowed, self.total_steps)

    def grants(self, received: dict[str, int], actors: list[str], updates: int, learning: bool,
               start: int | None = None) -> dict[str, int]:
        """Each actor's cumulative grant: what it has sent plus an equal share of the excess, in whole
        segments (an actor waits for a full segment's credit before starting one)."""
        total = sum(received.values())
        excess = max(0, self.allowed(total, updates, learning, start) - total)
        h = self.segment_length
        share = math.ceil(excess / max(1, len(actors)) / h) * h if excess > 0 else 0
        return {a: received.get(a, 0) + share for a in actors}
