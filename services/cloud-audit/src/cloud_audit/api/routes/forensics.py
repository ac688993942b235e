"""Forensics: chain verification, replay by the arbiter, "why was V2 told to wait?", JSONL export, ingest issues."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel

from ...domain.explain import explain
from ...domain.replay import COMPARED_FIELDS, compare
from ...models import (
    ChainProblem,
    CheckpointOut,
    Explanation,
    MissingRange,
    ReplayMismatch,
    ReplayReport,
    VerifiedChain,
    VerifyReport,
)
from ...replay import ArbiterReplayer, ReplayRefused, ReplayUnavailable
from ..deps import (
    AUTH_RESPONSES,
    ID_PATTERN,
    NOT_FOUND,
    ErrorOut,
    RunId,
    StoreDep,
    VehicleId,
    not_found,
    require_admin,
    require_read,
)

log = logging.getLogger(__name__)
router = APIRouter(responses=AUTH_RESPONSES, tags=["forensics"])
read = [Depends(require_read)]

MAX_PROBLEMS_LISTED = 1000
DEFAULT_DT_S = 0.1  # [s] the conductor's step, when a run's manifest was never received


@router.get("/runs/{run_id}/verify", response_model=VerifyReport, responses=NOT_FOUND, dependencies=read)
def verify(
    run_id: RunId,
    store: StoreDep,
    request: Request,
    deep: Annotated[
        bool, Query(description="Parse every record and re-hash it with mindcavs_proto.compute_hash (slower)")
    ] = False,
) -> VerifyReport:
    """Re-hash every record of the run and check each prev_hash link and gap of its MECs' chains, and that the
    stored chains reach the checkpoints their MECs signed (truncation, rewrite). `authenticated` says whether
    every chain is covered by a signature under a trusted root: False for records stored before signatures."""
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    report = store.verify_run(run_id, deep=deep, roots=request.app.state.trusted_roots)
    first = report.first_bad
    if not report.ok:
        log.warning(
            "run %s does not verify: %d problem(s), first at %s/%s",
            run_id,
            len(report.problems),
            first.mec_id if first else "?",
            first.seq if first else "?",
        )
    return VerifyReport(
        run_id=run_id,
        ok=report.ok,
        records=report.records,
        first_bad_seq=first.seq if first else None,
        first_bad_mec_id=first.mec_id if first else None,
        deep=deep,
        problems=[
            ChainProblem(mec_id=p.mec_id, seq=p.seq, problem=p.kind, detail=p.detail)
            for p in report.problems[:MAX_PROBLEMS_LISTED]
        ],
        problems_total=len(report.problems),
        missing=[MissingRange(mec_id=m, first=a, last=b) for m, a, b in report.missing],
        chains=[
            VerifiedChain(
                mec_id=c.mec_id, records=c.records, first_seq=c.first_seq, last_seq=c.last_seq, head_hash=c.head_hash,
                authenticated=report.authenticated.get(c.mec_id, False),
            )
            for c in report.chains
        ],
        authenticated=bool(report.chains) and all(report.authenticated.get(c.mec_id, False) for c in report.chains),
        checkpoints=[CheckpointOut(**vars(f)) for f in report.checkpoints],
    )


@router.post(
    "/runs/{run_id}/replay",
    response_model=ReplayReport,
    responses={**NOT_FOUND, 503: {"model": ErrorOut, "description": "The arbiter cannot be reached"}},
    dependencies=[Depends(require_admin)],
)
def replay(run_id: RunId, request: Request, store: StoreDep) -> ReplayReport:
    """Have the arbiter re-decide every recorded request of the run on its recorded context; compare the answers."""
    replayer: ArbiterReplayer | None = request.app.state.replayer
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    if replayer is None:
        raise HTTPException(status_code=503, detail="replay needs the service's Zenoh session to reach the arbiter")
    records = store.records(run_id)
    mismatches: list[ReplayMismatch] = []
    for record in records:
        brief = dict(
            record_id=record.record_id,
            mec_id=record.mec_id,
            seq=record.seq,
            request_id=record.request_id,
            vehicle_id=record.vehicle_id,
            step=record.step,
        )
        try:
            decision = replayer.redecide(record)
        except ReplayUnavailable as exc:
            raise HTTPException(status_code=503, detail=f"arbiter unreachable: {exc}") from None
        except ReplayRefused as exc:
            mismatches.append(ReplayMismatch(**brief, error=str(exc)))
            continue
        differences = compare(record, decision)
        if differences:
            mismatches.append(ReplayMismatch(**brief, differences=differences))
    log.info("replay of %s: %d of %d decisions matched", run_id, len(records) - len(mismatches), len(records))
    return ReplayReport(
        run_id=run_id,
        total=len(records),
        matched=len(records) - len(mismatches),
        mismatches=mismatches,
        compared_fields=list(COMPARED_FIELDS),
    )


@router.get(
    "/runs/{run_id}/vehicles/{vehicle_id}/explain",
    response_model=Explanation,
    responses=NOT_FOUND,
    dependencies=read,
)
def explain_vehicle(
    run_id: RunId,
    vehicle_id: VehicleId,
    store: StoreDep,
    t_s: Annotated[float, Query(ge=0, allow_inf_nan=False, description="Simulation time to explain [s]")],
) -> Explanation:
    """The decision in force for the vehicle at t_s, its rationale, the plans it conflicted with, the telemetry."""
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    if not store.vehicle_known(run_id, vehicle_id):
        raise not_found(f"vehicle in run {run_id!r}:", vehicle_id)
    dt_s = store.dt_s(run_id) or DEFAULT_DT_S
    records = store.vehicle_records(run_id, vehicle_id)
    return explain(run_id, vehicle_id, t_s, dt_s, records, store.frame_at(run_id, t_s))


@router.get(
    "/runs/{run_id}/export",
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "JSON lines: header, manifest, result(s), records (verbatim), telemetry frames",
            "content": {"application/x-ndjson": {"schema": {"type": "string"}}},
        },
        **NOT_FOUND,
    },
    dependencies=read,
)
def export(run_id: RunId, store: StoreDep) -> StreamingResponse:
    """The whole run as a JSONL bundle (one object per line with a `type`), usable as a training dataset."""
    if not store.run_known(run_id):
        raise not_found("run", run_id)
    return StreamingResponse(
        store.export_lines(run_id),
        media_type="application/x-ndjson",
        headers={"Content-Disposition": f'attachment; filename="{_filename(run_id)}.jsonl"'},
    )


class IssueOut(BaseModel):
    """A chain issue detected on ingest."""

    mec_id: str
    seq: int
    kind: str
    found: str
    detail: str


@router.get("/issues", response_model=list[IssueOut], dependencies=read)
def list_issues(
    store: StoreDep,
    mec_id: Annotated[str | None, Query(pattern=ID_PATTERN, description="Only this MEC's chain")] = None,
) -> list[IssueOut]:
    """Every chain issue detected on ingest: bad hashes, broken links, refused conflicting copies."""
    return [IssueOut(**issue.__dict__) for issue in store.issues(mec_id)]


def _filename(run_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in run_id) or "run"
