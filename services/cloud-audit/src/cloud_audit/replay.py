"""Zenoh client of the arbiter's replay queryable: one recorded request re-decided by the arbiter's own code."""

from __future__ import annotations

import zenoh
from mindcavs_proto import AuditRecord, Decision, Keys
from mindcavs_proto.bus import QueryError, query


class ReplayUnavailable(RuntimeError):
    """Nobody answered on the replay key in time: the arbiter is not running or not reachable."""


class ReplayRefused(RuntimeError):
    """The arbiter answered with an error (e.g. it cannot rebuild the record's context)."""


class ArbiterReplayer:
    """Asks `Keys.arbiter_replay()` (payload: the AuditRecord; answer: a Decision), with a timeout per record."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> None:
        self.session = session
        self.key = keys.arbiter_replay()
        self.timeout_s = timeout_s

    def redecide(self, record: AuditRecord) -> Decision:
        """The arbiter's decision for the recorded request and context; raises ReplayUnavailable / ReplayRefused."""
        try:
            decision = query(self.session, self.key, record, Decision, self.timeout_s)
        except QueryError as exc:
            raise ReplayRefused(str(exc)) from None
        if decision is None:
            raise ReplayUnavailable(
                f"no answer on {self.key} within {self.timeout_s:g} s: is mec-arbiter running and connected "
                "to the same Zenoh router and region?"
            )
        return decision
