"""Read models of the audit store and answers of the HTTP API (not wire types)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from mindcavs_proto import (
    ActivePlan,
    AuditRecord,
    DecisionKind,
    DirectiveCause,
    Intent,
    Plan,
    RunManifest,
    RunResult,
    SeqRange,
    TelemetryFrame,
    ValidatorVerdict,
    VehicleTelemetry,
)
from pydantic import BaseModel, ConfigDict, Field

DECISION_KINDS: tuple[DecisionKind, ...] = ("ACK", "PLAN", "NACK")


def empty_counts() -> dict[DecisionKind, int]:
    """A per-kind count with every decision kind present (so clients never miss a key)."""
    return {kind: 0 for kind in DECISION_KINDS}


class RunSummary(BaseModel):
    """One run as the cloud knows it: from its manifest, its records, or both."""

    model_config = ConfigDict(frozen=True)

    run_id: str
    scenario: str | None = Field(default=None, description="Scenario name; None while no manifest was received")
    mode: str | None = Field(default=None, description="Policy mode (ia, fcfs, marl, mind)")
    seed: int | None = None
    created: datetime | None = Field(default=None, description="When the cloud stored the run's manifest (UTC)")
    records: int = Field(default=0, description="Audit records stored for the run")
    counts: dict[DecisionKind, int] = Field(default_factory=empty_counts, description="Records per decision kind")


class RunDetail(RunSummary):
    """A run with its manifest and metrics (each None until received) and how many telemetry frames are stored."""

    manifest: RunManifest | None = None
    metrics: RunResult | None = Field(default=None, description="The conductor's RunResult (latest received)")
    telemetry_frames: int = Field(default=0, description="10 Hz telemetry frames stored for the run")


class ChainHealth(BaseModel):
    """One MEC's audit chain as stored: the numbers its AuditAck carries."""

    mec_id: str
    records: int
    highest_seq: int | None
    stored_through_seq: int = Field(description="End of the gap-free prefix from seq 0; -1 if seq 0 is missing")
    missing: list[SeqRange] = Field(description="Sequence numbers not stored, within [0, highest_seq]")
    missing_count: int
    conflicts: list[int] = Field(description="Seqs for which a copy with different content was offered and refused")


class IngestHealth(BaseModel):
    """Counters of the ingest since the service started."""

    received: int
    inserted: int
    duplicates: int
    conflicts: int
    dropped: int
    failed: int
    pending: int = Field(description="Items received but not written yet")
    quarantined: int = Field(default=0, description="Records and checkpoints refused as not authentic")
    checkpoints: int = Field(default=0, description="Signed checkpoints accepted")
    verification: dict[str, int] = Field(
        default_factory=dict, description="Signature checks: accepted, and refusals by reason (empty: not checked)"
    )


class Health(BaseModel):
    """Answer of GET /health."""

    status: str = Field(description="ok, or unavailable when the database cannot be queried")
    database: str = Field(description="SQLAlchemy dialect of the store, e.g. sqlite or postgresql")
    records: int | None = Field(default=None, description="Audit records stored in total")
    schema_revision: str | None = Field(default=None, description="Alembic revision of the database")
    chains_ok: bool | None = Field(
        default=None, description="False when any chain has a gap or an issue was detected on ingest"
    )
    chains: list[ChainHealth] = Field(default_factory=list)
    issues: dict[str, int] = Field(
        default_factory=dict, description="Issues detected on ingest, by kind (bad_hash, link_broken, conflict, ...)"
    )
    ingest: IngestHealth | None = None


class RecordPage(BaseModel):
    """A page of a run's audit records, in (mec_id, seq) order."""

    run_id: str
    total: int = Field(description="Records matching the filters, over all pages")
    limit: int
    offset: int
    records: list[AuditRecord]


class TelemetryPage(BaseModel):
    """A page of a run's telemetry frames, in step order."""

    run_id: str
    total: int
    limit: int
    offset: int
    frames: list[TelemetryFrame]


class ChainProblem(BaseModel):
    """Something wrong in a chain at one sequence number."""

    mec_id: str
    seq: int
    problem: str = Field(
        description="bad_hash, not_canonical, unreadable, link_broken, bad_genesis, missing; against the MECs' "
        "signed checkpoints: bad_checkpoint, truncated, checkpoint_mismatch, no_final_checkpoint"
    )
    detail: str


class MissingRange(BaseModel):
    mec_id: str
    first: int
    last: int


class VerifiedChain(BaseModel):
    mec_id: str
    records: int
    first_seq: int
    last_seq: int
    head_hash: str = Field(description="Hash of the run's last record of this MEC: compare with the arbiter's")
    authenticated: bool = Field(
        default=False,
        description="Covered by a checkpoint or record signature of this MEC under a trusted root, with no problem "
        "in the chain; False for chains stored before signatures (or without a trust bundle configured)",
    )


class CheckpointOut(BaseModel):
    """A MEC's signed checkpoint of the run, and whether the stored chain reaches it."""

    mec_id: str
    seq: int
    head_hash: str
    count: int
    final: bool
    signature: str = Field(description="valid, unchecked (no trusted root configured) or the refusal reason")
    reached: bool


class VerifyReport(BaseModel):
    """Answer of GET /runs/{run_id}/verify: the run's records re-hashed and their links and gaps checked."""

    run_id: str
    ok: bool
    records: int
    first_bad_seq: int | None = Field(description="Lowest sequence number with a problem (of first_bad_mec_id)")
    first_bad_mec_id: str | None = None
    deep: bool = Field(description="True when every record was parsed and re-hashed with compute_hash")
    problems: list[ChainProblem]
    problems_total: int
    missing: list[MissingRange]
    chains: list[VerifiedChain]
    authenticated: bool = Field(
        default=False, description="Every chain of the run is authenticated (see VerifiedChain.authenticated)"
    )
    checkpoints: list[CheckpointOut] = []


class FieldDifference(BaseModel):
    field: str
    recorded: Any
    replayed: Any


class ReplayMismatch(BaseModel):
    """A recorded decision the arbiter re-decided differently (or could not re-decide)."""

    record_id: str
    mec_id: str
    seq: int
    request_id: str
    vehicle_id: str
    step: int
    differences: list[FieldDifference] = Field(default_factory=list)
    error: str | None = Field(default=None, description="Set when the arbiter answered with an error")


class ReplayReport(BaseModel):
    """Answer of POST /runs/{run_id}/replay."""

    run_id: str
    total: int
    matched: int
    mismatches: list[ReplayMismatch]
    compared_fields: list[str]


class DecisionBrief(BaseModel):
    """One recorded decision, with its times in seconds."""

    record_id: str
    mec_id: str
    seq: int
    request_id: str
    kind: DecisionKind
    decided_step: int
    decided_time_s: float
    effective_step: int
    effective_time_s: float
    rationale: str
    reasoner: str
    verdict: ValidatorVerdict
    intent: Intent
    plan: Plan = Field(description="The plan the vehicle proposed (of a directive: the causing request's)")
    approved_plan: Plan | None
    caused_by: DirectiveCause | None = Field(
        default=None, description="A directive (joint revision): the request whose decision asked this vehicle to yield"
    )


class PlanInForce(BaseModel):
    """The approved plan the vehicle follows at t_s (the latest ACK/PLAN in effect)."""

    record_id: str
    kind: DecisionKind
    plan: Plan
    since_s: float
    until_s: float = Field(description="since_s plus the plan's duration")
    running: bool = Field(description="False when the plan's primitives are all done by t_s")


class Explanation(BaseModel):
    """Answer of GET /runs/{run_id}/vehicles/{vehicle_id}/explain."""

    run_id: str
    vehicle_id: str
    t_s: float
    dt_s: float
    summary: str = Field(description="One sentence: what the vehicle was told to do at t_s, and why")
    decision: DecisionBrief | None = Field(description="The latest decision in effect at t_s")
    rationale: str | None
    conflicting_plans: list[ActivePlan] = Field(description="Active plans the decision conflicted with")
    context_plans: list[ActivePlan] = Field(description="Every active plan the decision was taken against")
    plan_in_force: PlanInForce | None
    pending: list[DecisionBrief] = Field(description="Decisions taken by t_s that take effect later")
    vehicle: VehicleTelemetry | None = Field(description="The vehicle in the telemetry frame at or before t_s")
    telemetry: TelemetryFrame | None = Field(description="The telemetry frame at or before t_s")
