"""Audit records: a run's records (filtered, paginated) and one record by id."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query
from mindcavs_proto import AuditRecord, DecisionKind

from ...models import RecordPage
from ..deps import (
    AUTH_RESPONSES,
    ID_PATTERN,
    NOT_FOUND,
    RecordId,
    RunId,
    StoreDep,
    check_window,
    not_found,
    require_read,
)

router = APIRouter(dependencies=[Depends(require_read)], responses=AUTH_RESPONSES, tags=["records"])

MAX_PAGE = 1000


@router.get("/runs/{run_id}/records", response_model=RecordPage, responses=NOT_FOUND)
def list_records(
    run_id: RunId,
    store: StoreDep,
    vehicle_id: Annotated[str | None, Query(pattern=ID_PATTERN, description="Only this vehicle's records")] = None,
    kind: Annotated[DecisionKind | None, Query(description="Only decisions of this kind")] = None,
    from_s: Annotated[
        float | None, Query(allow_inf_nan=False, description="Decided at or after this sim time [s]")
    ] = None,
    to_s: Annotated[
        float | None, Query(allow_inf_nan=False, description="Decided at or before this sim time [s]")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Records per page")] = 100,
    offset: Annotated[int, Query(ge=0, le=10**9, description="Records to skip")] = 0,
) -> RecordPage:
    """A page of the run's audit records, in (mec_id, seq) order, with the total matching the filters."""
    check_window(from_s, to_s)
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    total, page = store.record_page(
        run_id, vehicle_id=vehicle_id, kind=kind, from_s=from_s, to_s=to_s, limit=limit, offset=offset
    )
    return RecordPage(run_id=run_id, total=total, limit=limit, offset=offset, records=page)


@router.get("/records/{record_id}", response_model=AuditRecord, responses=NOT_FOUND)
def get_record(record_id: RecordId, store: StoreDep) -> AuditRecord:
    """One audit record, exactly as stored (its hash verifies with mindcavs_proto.compute_hash)."""
    record = store.get_record(record_id)
    if record is None:
        raise not_found("record", record_id)
    return record
