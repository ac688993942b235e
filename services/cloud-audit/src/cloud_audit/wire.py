"""Wire types and keys of the never-lost protocol that are not in mindcavs_proto yet (they are meant to move there).

Until proto has them, this module is the one place where they are spelled:
- `AuditAck`, `SeqRange` -> `mindcavs_proto.audit`
- `audit_ack_key(keys, mec_id)` -> `Keys.audit_ack(mec_id)`, `audit_ack_all_key(keys)` -> `Keys.audit_ack_all()`
If proto grows those methods, they are used instead (so the two can never disagree).
"""

from __future__ import annotations

from mindcavs_proto import SCHEMA_VERSION, Keys, WireModel
from pydantic import Field, model_validator

_FORBIDDEN_IN_CHUNK = "/*$?#@ "


class SeqRange(WireModel):
    """An inclusive range of per-MEC sequence numbers."""

    first: int = Field(ge=0)
    last: int = Field(ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> SeqRange:
        if self.last < self.first:
            raise ValueError("last must be >= first")
        return self


class AuditAck(WireModel):
    """What the cloud has durably stored of one MEC's audit chain (published after commits and periodically).

    Every seq <= `highest_seq` that is not inside one of `missing` is stored (committed), so the arbiter may drop
    it from its spool. `missing` covers [0, highest_seq]; `stored_through_seq` is the end of the gap-free prefix
    (-1 when seq 0 is missing) and `stored_through_hash` the hash stored for it, which the arbiter compares with
    its own to detect a forked or altered chain. `conflicts` lists seqs for which a copy with different content
    was offered: the stored one is kept, the offered one is refused and will never be acknowledged otherwise.
    """

    schema_version: int = SCHEMA_VERSION
    mec_id: str
    stored_through_seq: int = Field(ge=-1)
    stored_through_hash: str | None = None
    highest_seq: int | None = Field(default=None, ge=0, description="None while nothing of this MEC is stored")
    missing: tuple[SeqRange, ...] = ()
    missing_truncated: bool = Field(default=False, description="True when only the first ranges are listed")
    conflicts: tuple[int, ...] = ()
    records: int = Field(ge=0, description="Records of this MEC stored")
    wall_time_unix_s: float


def _chunk(value: str, what: str) -> str:
    if not value or any(c in value for c in _FORBIDDEN_IN_CHUNK):
        raise ValueError(f"{what} {value!r} is not a valid key-expression chunk")
    return value


def audit_ack_key(keys: Keys, mec_id: str) -> str:
    """`…/audit-ack/<mec_id>`: where the cloud publishes, and answers queries for, one MEC's AuditAck."""
    builder = getattr(keys, "audit_ack", None)
    if builder is not None:
        return builder(mec_id)
    return f"{keys.prefix}/audit-ack/{_chunk(mec_id, 'MEC id')}"


def audit_ack_all_key(keys: Keys) -> str:
    """`…/audit-ack/*`: the cloud's ack queryable (one reply per stored MEC for a wildcard query)."""
    builder = getattr(keys, "audit_ack_all", None)
    if builder is not None:
        return builder()
    return f"{keys.prefix}/audit-ack/*"
