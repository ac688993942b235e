"""Read models of the audit store, shared by the store and the HTTP API (not wire types)."""

from __future__ import annotations

from datetime import datetime

from mindcavs_proto import DecisionKind, RunManifest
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
    """A run with its full manifest (None when only records of the run were received)."""

    manifest: RunManifest | None = None


class Health(BaseModel):
    """Answer of GET /health."""

    status: str = Field(description="ok, or unavailable when the database cannot be queried")
    database: str = Field(description="SQLAlchemy dialect of the store, e.g. sqlite or postgresql")
    records: int | None = Field(default=None, description="Audit records stored in total")
