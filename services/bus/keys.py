"""Every Zenoh key expression of the wire protocol, in one place (DESIGN.md section 4)."""

from __future__ import annotations

import re

_SAFE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def _check(part: str, what: str) -> str:
    if not _SAFE.match(part):
        raise ValueError(f"{what} {part!r} must be 1-64 characters of letters, digits, '_', '-', '.'")
    return part


class Keys:
    def __init__(self, run: str):
        self.run = _check(run, "run id")
        self.root = f"trend/{run}"

    @classmethod
    def every_run(cls) -> Keys:
        """The same key expressions with the run as a wildcard (``trend/*/...``): access-control rules."""
        keys = cls.__new__(cls)
        keys.run, keys.root = "*", "trend/*"
        return keys

    def segment(self, actor: str) -> str:
        return f"{self.root}/segment/{_check(actor, 'actor id')}"

    @property
    def segments(self) -> str:
        return f"{self.root}/segment/*"

    @property
    def policy(self) -> str:
        return f"{self.root}/policy"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    def query(self, qid: int) -> str:
        return f"{self.root}/query/{qid}"

    @property
    def queries(self) -> str:
        return f"{self.root}/query/*"

    def label(self, qid: int) -> str:
        return f"{self.root}/label/{qid}"

    @property
    def label_stream(self) -> str:
        return f"{self.root}/label/*"

    @property
    def labels(self) -> str:
        """Queryable: every stored label since a sequence number (``?since=N``)."""
        return f"{self.root}/labels"

    def eval(self, actor: str) -> str:
        return f"{self.root}/eval/{_check(actor, 'actor id')}"

    @property
    def evals(self) -> str:
        return f"{self.root}/eval/*"

    def alive(self, role: str, ident: str) -> str:
        return f"{self.root}/alive/{_check(role, 'role')}/{_check(ident, 'id')}"

    def alive_of(self, role: str) -> str:
        """Every liveliness token of one role."""
        return f"{self.root}/alive/{_check(role, 'role')}/*"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        parts = str(key).split("/")
        if len(parts) == 5 and parts[:3] == ["trend", self.run, "alive"]:
            return parts[3], parts[4]
        return None
