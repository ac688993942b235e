"""Runs: the list, one run's manifest and metrics, its telemetry."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query

from ...models import RunDetail, RunSummary, TelemetryPage
from ..deps import AUTH_RESPONSES, NOT_FOUND, RunId, StoreDep, check_window, not_found, require_read

router = APIRouter(dependencies=[Depends(require_read)], responses=AUTH_RESPONSES, tags=["runs"])

MAX_FRAMES = 100_000  # one page of telemetry: a 10 Hz run of almost 3 hours


@router.get("/runs", response_model=list[RunSummary])
def list_runs(store: StoreDep) -> list[RunSummary]:
    """Every known run with its record counts per decision kind."""
    return store.list_runs()


@router.get("/runs/{run_id}", response_model=RunDetail, responses=NOT_FOUND)
def get_run(run_id: RunId, store: StoreDep) -> RunDetail:
    """One run's manifest, metrics (the conductor's RunResult) and record counts."""
    run = store.get_run(run_id)
    if run is None:
        raise not_found("run", run_id)
    return run


@router.get("/runs/{run_id}/telemetry", response_model=TelemetryPage, responses=NOT_FOUND)
def get_telemetry(
    run_id: RunId,
    store: StoreDep,
    from_s: Annotated[float | None, Query(allow_inf_nan=False, description="First sim time [s], inclusive")] = None,
    to_s: Annotated[float | None, Query(allow_inf_nan=False, description="Last sim time [s], inclusive")] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_FRAMES)] = 10_000,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> TelemetryPage:
    """The run's 10 Hz telemetry frames within [from_s, to_s], in step order."""
    check_window(from_s, to_s)
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    total, frames = store.telemetry_page(run_id, from_s=from_s, to_s=to_s, limit=limit, offset=offset)
    return TelemetryPage(run_id=run_id, total=total, limit=limit, offset=offset, frames=frames)
