"""HTTP API of the audit store (FastAPI): health, runs, records, telemetry, verification, replay, explain, export."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version

from fastapi import Depends, FastAPI
from mindcavs_proto.security import Certificate

from ..auth import AccessPolicy, Scope
from ..domain.chain import ChainMonitor
from ..models import IngestHealth
from ..replay import ArbiterReplayer
from ..store import AuditStore
from .deps import BAD_PARAMETERS, reject_unknown_query
from .routes import forensics, health, records, runs

DESCRIPTION = """Append-only, hash-chained audit store of MIND-CAVs runs.

Authentication: `Authorization: Bearer <token>` with a token from `AUDIT_API_TOKENS` (scopes `read` and
`admin`; admin implies read). Without configured tokens, reading is open and admin routes are disabled.
"""


def _version() -> str:
    try:
        return version("mindcavs-cloud-audit")
    except PackageNotFoundError:
        return "0.0.0"


def create_app(
    store: AuditStore,
    *,
    tokens: Mapping[str, Scope] | None = None,
    open_reads: bool = True,
    replayer: ArbiterReplayer | None = None,
    monitor: ChainMonitor | None = None,
    ingest_health: Callable[[], IngestHealth] | None = None,
    trusted_roots: Sequence[Certificate] = (),
) -> FastAPI:
    """Build the API around an open store (the caller owns and closes the store).

    `replayer` reaches the arbiter for POST /replay (503 without one); `monitor` is the ingest's live chain
    view for /health (without one it is read from the database on each call); `ingest_health` its counters.
    """
    app = FastAPI(
        title="MIND-CAVs cloud audit",
        version=_version(),
        description=DESCRIPTION,
        dependencies=[Depends(reject_unknown_query)],
        responses=BAD_PARAMETERS,
    )
    app.state.store = store
    app.state.access = AccessPolicy(tokens or {}, open_reads=open_reads)
    app.state.replayer = replayer
    app.state.monitor = monitor
    app.state.ingest_health = ingest_health
    app.state.trusted_roots = tuple(trusted_roots)  # /verify checks checkpoints and signatures against these
    for module in (health, runs, records, forensics):
        app.include_router(module.router)
    return app
