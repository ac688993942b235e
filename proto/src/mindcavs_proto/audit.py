"""Audit record R = <I, P, P-hat, o, d> with ids, sequence number, times and its hash chain."""

from __future__ import annotations

import hashlib
import json

from pydantic import Field, model_validator

from .base import SCHEMA_VERSION, WireModel
from .intent import DecisionKind, Intent, Plan, ValidatorVerdict
from .kinematics import BSM, Observation
from .scenario import RoadSpec

GENESIS_HASH = "0" * 64


class ActivePlan(WireModel):
    """An approved plan in the arbiter's database D, with the state it started from."""

    vehicle_id: str
    request_id: str
    plan: Plan
    start_step: int
    start_sim_time_s: float
    start_x_m: float
    start_lane: int
    start_speed_mps: float


class ReplayContext(WireModel):
    """What re-deciding a recorded request needs beyond I, P, o and D: the arbiter's inputs at decision time."""

    request_step: int
    request_sim_time_s: float
    decided_step: int
    bsms: tuple[BSM, ...] = Field(description="Latest states of the vehicles relevant to the decision")
    road: RoadSpec
    dt_s: float
    mode: str
    seed: int
    limits: dict[str, float | int]
    latency: dict[str, float]
    jitter_s: float
    reasoner: str
    raw_output: str | None = Field(default=None, description="An LLM reasoner's verbatim answer, replayed as is")
    batch_index: int = 0
    batch_size: int = 1


class AuditRecord(WireModel):
    """One arbitration outcome, immutable once written; `hash` covers every other field."""

    schema_version: int = SCHEMA_VERSION
    record_id: str
    mec_id: str
    seq: int = Field(ge=0, description="Per-MEC sequence number, gap-free")
    run_id: str
    request_id: str
    vehicle_id: str
    kind: DecisionKind
    step: int
    sim_time_s: float
    effective_step: int
    wall_time_unix_s: float
    arbitration_latency_ms: float
    reasoner: str
    config_version: str
    intent: Intent
    plan: Plan
    approved_plan: Plan | None
    observation: Observation
    rationale: str
    verdict: ValidatorVerdict
    context: tuple[ActivePlan, ...] = Field(default=(), description="Active plans the decision was taken against")
    replay: ReplayContext | None = Field(default=None, description="Inputs needed to re-decide exactly (replay)")
    prev_hash: str
    hash: str = ""


def canonical_bytes(record: AuditRecord) -> bytes:
    """Canonical encoding hashed into the chain: sorted-key compact JSON of all fields but `hash`."""
    data = record.model_dump(mode="json", exclude={"hash"})
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def compute_hash(record: AuditRecord) -> str:
    """SHA-256 of the record's canonical encoding (which includes `prev_hash`)."""
    return hashlib.sha256(canonical_bytes(record)).hexdigest()


def seal(record: AuditRecord) -> AuditRecord:
    """Return the record with its `hash` filled in."""
    return record.model_copy(update={"hash": compute_hash(record)})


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
