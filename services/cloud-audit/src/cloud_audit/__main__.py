"""Entrypoint of cloud-audit: open the store, ingest from Zenoh, serve the HTTP API until SIGTERM/SIGINT.

`cloud-audit` (or `cloud-audit serve`) runs the service; `cloud-audit migrate` migrates the database and exits.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import signal
import sys
from types import FrameType

import uvicorn
from mindcavs_proto import Keys
from mindcavs_proto.bus import declare_liveliness, open_session
from mindcavs_proto.security import Identity, SecurityError, load_identity
from mindcavs_proto.settings import load_settings

from .api import create_app
from .domain.chain import ChainMonitor
from .ingest import Ingest
from .models import IngestHealth
from .replay import ArbiterReplayer
from .settings import AuditSettings
from .store import AuditStore, StoreError
from .writer import AuditWriter

SERVICE = "cloud-audit"
INSTANCE = "main"
STOP_TIMEOUT_S = 30.0  # [s] longest wait for the writer to flush at shutdown

log = logging.getLogger("cloud_audit")


class _Shutdown:
    """SIGTERM/SIGINT handler that asks the server to stop, whenever the signal arrives.

    uvicorn installs its own handlers while serving and re-raises the signal afterwards; this handler is
    the one it restores, so the re-raised signal ends up here instead of killing the process mid-flush.
    """

    def __init__(self) -> None:
        self.requested = False
        self.server: uvicorn.Server | None = None

    def __call__(self, signum: int, _frame: FrameType | None) -> None:
        if not self.requested:
            log.info("%s received, shutting down", signal.Signals(signum).name)
        self.requested = True
        if self.server is not None:
            self.server.should_exit = True

    def install(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self)


def api_url(host: str, port: int) -> str:
    """The base URL of the API for a bind address."""
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


async def _serve(server: uvicorn.Server, url: str) -> bool:
    """Serve until `server.should_exit`; False when the server could not start (e.g. the port is taken)."""

    async def serve() -> bool:
        try:
            await server.serve()
        except SystemExit:  # uvicorn's way of saying it cannot bind; caught here, not left in the task
            return False
        return True

    task = asyncio.create_task(serve())
    # Announce the URL only once the socket is bound, so the log line can be trusted.
    while not server.started and not task.done():
        await asyncio.sleep(0.02)
    if server.started:
        log.info("API at %s", url)
    return await task


def run(settings: AuditSettings) -> int:
    """Run the service until a signal; returns the process exit status."""
    shutdown = _Shutdown()
    shutdown.install()
    try:
        keys = Keys(settings.region)
    except ValueError as exc:
        log.error("bad setting AUDIT_REGION: %s", exc)
        return 2
    try:
        identity = load_identity(settings.key_file, settings.cert_file, settings.trust_bundle, settings.trusted_roots)
    except SecurityError as exc:
        log.error("AUDIT_KEY_FILE / AUDIT_CERT_FILE / AUDIT_TRUST_BUNDLE / AUDIT_TRUSTED_ROOTS: %s", exc)
        return 2
    if identity.verifier is None:
        log.warning("no AUDIT_TRUST_BUNDLE: audit records are stored unauthenticated, as before signatures")
    if identity.signer is None:
        log.warning("no AUDIT_KEY_FILE: acks are unsigned (an arbiter with a trust bundle ignores them)")
    try:
        store = AuditStore(settings.database_url, migrate_schema=settings.auto_migrate,
                           verify_workers=settings.verify_workers)
    except StoreError as exc:
        log.error("AUDIT_DATABASE_URL: %s", exc)
        return 1
    try:
        log.info("store %s (%s, schema revision %s)", store.url, store.dialect, store.revision)
        return _run_with_store(settings, keys, store, shutdown, identity)
    finally:
        store.close()


def _loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _run_with_store(
    settings: AuditSettings, keys: Keys, store: AuditStore, shutdown: _Shutdown, identity: Identity
) -> int:
    url = api_url(settings.api_host, settings.api_port)
    tokens = settings.tokens
    if not tokens and not settings.api_open_reads:
        log.warning("no AUDIT_API_TOKENS and AUDIT_API_OPEN_READS=false: %s answers 401 to every read", url)
    elif not tokens:
        level = logging.INFO if _loopback(settings.api_host) else logging.WARNING
        log.log(level, "no AUDIT_API_TOKENS: reading is open to anyone who reaches %s, admin routes are disabled", url)
    monitor = ChainMonitor()
    try:
        monitor.load(store.seq_islands())
    except Exception as exc:
        log.error("AUDIT_DATABASE_URL: cannot read the stored chains of %s: %s", store.url, exc)
        return 1
    for state in monitor.states():
        if state.missing_count:
            log.warning(
                "chain of %s is missing %d record(s) (first gap %s)",
                state.mec_id,
                state.missing_count,
                state.missing[0],
            )
    writer = AuditWriter(store, settings.batch_size, settings.flush_interval_s, monitor=monitor,
                         verifier=identity.verifier)

    def ingest_health() -> IngestHealth:
        stats = writer.stats
        return IngestHealth(
            received=stats.received,
            inserted=stats.inserted,
            duplicates=stats.duplicates,
            conflicts=stats.conflicts,
            dropped=stats.dropped,
            failed=stats.failed,
            pending=writer.pending,
            quarantined=stats.quarantined,
            checkpoints=stats.checkpoints,
            verification=identity.verifier.snapshot() if identity.verifier is not None else {},
        )

    try:
        session = open_session(settings)
    except Exception as exc:  # zenoh raises its own ZError; the message is what the user needs
        log.error(
            "cannot open the Zenoh session (AUDIT_ZENOH_CONNECT=%s): %s",
            settings.zenoh_connect,
            " ".join(str(exc).split()),
        )
        return 1
    # Closing the session is what lets the process exit: zenoh's threads are not daemon threads.
    with session:
        app = create_app(
            store,
            tokens=tokens,
            open_reads=settings.api_open_reads,
            replayer=ArbiterReplayer(session, keys, settings.replay_timeout_s),
            monitor=monitor,
            ingest_health=ingest_health,
            trusted_roots=identity.trusted_roots,
        )
        server = uvicorn.Server(
            uvicorn.Config(app, host=settings.api_host, port=settings.api_port, log_level="warning")
        )
        shutdown.server = server
        ingest = Ingest(session, keys, writer, ack_interval_s=settings.ack_interval_s, identity=identity)
        ingest.start()
        # Declared after the subscribers: a peer that sees the token can rely on records being ingested.
        token = declare_liveliness(session, keys.alive(SERVICE, INSTANCE))
        status = 0
        try:
            if not shutdown.requested and not asyncio.run(_serve(server, url)):
                log.error("cannot serve the API on %s (AUDIT_API_HOST / AUDIT_API_PORT)", url)
                status = 1
        finally:
            # Token first (peers see us going), then subscribers, then the flush of everything received.
            token.undeclare()
            stats = ingest.stop(STOP_TIMEOUT_S)
            log.info(
                "stopped: %d records stored, %d duplicates, %d issues, %d runs, %d results, %d frames, "
                "%d dropped, %d failed",
                stats.inserted,
                stats.duplicates,
                stats.issues,
                stats.runs,
                stats.results,
                stats.frames,
                stats.dropped,
                stats.failed,
            )
    return status


def migrate_only(settings: AuditSettings) -> int:
    """`cloud-audit migrate`: bring the database to the newest schema revision and exit."""
    try:
        with AuditStore(settings.database_url, migrate_schema=True) as store:
            log.info("database %s is at schema revision %s", store.url, store.revision)
    except StoreError as exc:
        log.error("AUDIT_DATABASE_URL: %s", exc)
        return 1
    return 0


def main(argv: list[str] | None = None) -> None:
    """Console script `cloud-audit` and `python -m cloud_audit`."""
    parser = argparse.ArgumentParser(
        prog="cloud-audit",
        description=__doc__,
        epilog="Settings come from AUDIT_* environment variables (see the service README).",
    )
    parser.add_argument("command", nargs="?", choices=("serve", "migrate"), default="serve")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    settings = load_settings(AuditSettings, SERVICE)
    logging.basicConfig(level=settings.log_level_number, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    raise SystemExit(migrate_only(settings) if args.command == "migrate" else run(settings))


if __name__ == "__main__":
    main()
