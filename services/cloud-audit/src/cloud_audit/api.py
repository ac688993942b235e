"""HTTP API of the audit store (FastAPI): health and runs; replay and chain verification will join here."""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse

from .models import Health, RunDetail, RunSummary
from .store import AuditStore

log = logging.getLogger(__name__)


def get_store(request: Request) -> AuditStore:
    """The store the app was created with (tests and future routes override it via dependency_overrides)."""
    return request.app.state.store


StoreDep = Annotated[AuditStore, Depends(get_store)]

router = APIRouter()


# Routes are plain `def`: the store blocks, so FastAPI runs them in its thread pool, off the event loop.
@router.get("/health", response_model=Health, responses={503: {"model": Health}})
def health(store: StoreDep) -> Health | JSONResponse:
    """Whether the service can query its database, and how many records it holds."""
    try:
        records = store.count_records()
    except Exception as exc:  # any database failure means "unavailable", never a 500 with a trace
        log.warning("health check failed: %s", exc)
        return JSONResponse(status_code=503, content=Health(status="unavailable", database=store.dialect).model_dump())
    return Health(status="ok", database=store.dialect, records=records)


@router.get("/runs", response_model=list[RunSummary])
def list_runs(store: StoreDep) -> list[RunSummary]:
    """Every known run with its record counts per decision kind."""
    return store.list_runs()


@router.get("/runs/{run_id}", response_model=RunDetail, responses={404: {"description": "Unknown run"}})
def get_run(run_id: str, store: StoreDep) -> RunDetail:
    """One run's manifest and record counts."""
    run = store.get_run(run_id)
    if run is None:
        raise HTTPException(status_code=404, detail=f"unknown run {run_id!r}")
    return run


def _version() -> str:
    try:
        return version("mindcavs-cloud-audit")
    except PackageNotFoundError:
        return "0.0.0"


def create_app(store: AuditStore) -> FastAPI:
    """Build the API around an open store (the caller owns and closes the store)."""
    app = FastAPI(title="MIND-CAVs cloud audit", version=_version(), description="Append-only audit store of runs")
    app.state.store = store
    app.include_router(router)
    return app
