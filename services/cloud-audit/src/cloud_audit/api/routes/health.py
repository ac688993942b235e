"""GET /health: can the database be queried, what is stored, are the chains complete."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from mindcavs_proto import SeqRange

from ...domain.chain import ChainMonitor
from ...models import ChainHealth, Health
from ..deps import AUTH_RESPONSES, StoreDep, require_read

log = logging.getLogger(__name__)
router = APIRouter(dependencies=[Depends(require_read)], responses=AUTH_RESPONSES, tags=["health"])


# Routes are plain `def`: the store blocks, so FastAPI runs them in its thread pool, off the event loop.
@router.get("/health", response_model=Health, responses={503: {"model": Health}})
def health(request: Request, store: StoreDep) -> Health | JSONResponse:
    """Whether the service can query its database; what it holds, and any gap or issue in the audit chains."""
    monitor: ChainMonitor | None = request.app.state.monitor
    try:
        records = store.count_records()
        issues = store.issue_counts()
        if monitor is None:  # no ingest in this process: the database is the only view
            monitor = ChainMonitor()
            monitor.load(store.seq_islands())
    except Exception as exc:  # any database failure means "unavailable", never a 500 with a trace
        log.warning("health check failed: %s", exc)
        body = Health(status="unavailable", database=store.dialect, schema_revision=store.revision)
        return JSONResponse(status_code=503, content=body.model_dump(mode="json"))
    chains = [
        ChainHealth(
            mec_id=s.mec_id,
            records=s.records,
            highest_seq=s.highest_seq,
            stored_through_seq=s.stored_through_seq,
            missing=[SeqRange(first=a, last=b) for a, b in s.missing],
            missing_count=s.missing_count,
            conflicts=list(s.conflicts),
        )
        for s in monitor.states()
    ]
    ingest = request.app.state.ingest_health
    return Health(
        status="ok",
        database=store.dialect,
        records=records,
        schema_revision=store.revision,
        chains_ok=not issues and all(c.missing_count == 0 for c in chains),
        chains=chains,
        issues=issues,
        ingest=ingest() if ingest is not None else None,
    )
