"""Append-only audit store on SQLAlchemy Core (SQLite or PostgreSQL): records are inserted, never changed."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from mindcavs_proto import AuditRecord, RunManifest
from sqlalchemy import (
    BigInteger,
    Column,
    DateTime,
    Engine,
    Float,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    func,
    select,
    tuple_,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.exc import (
    ArgumentError,
    DBAPIError,
    DisconnectionError,
    InterfaceError,
    NoSuchModuleError,
    OperationalError,
    SQLAlchemyError,
)
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from sqlalchemy.pool import StaticPool

from .models import RunDetail, RunSummary, empty_counts

log = logging.getLogger(__name__)

# Measured with bench/bench_ingest.py (WAL, 2 cores): committing per 100 records FULL gives ~10 k rec/s against
# ~11 k for NORMAL (per record: ~1.1 k vs ~2.5 k). An audit trail should survive a power cut, so FULL it is.
SQLITE_SYNCHRONOUS = "FULL"
SQLITE_BUSY_TIMEOUT_MS = 5000  # the API reads while the writer commits; wait instead of failing "database is locked"
POSTGRES_CONNECT_TIMEOUT_S = 10  # an unreachable host must fail start-up, not hang it

metadata = MetaData()

audit_records = Table(
    "audit_records",
    metadata,
    Column("record_id", String(128), primary_key=True),
    Column("mec_id", String(128), nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("run_id", String(128), nullable=False),
    Column("vehicle_id", String(128), nullable=False),
    Column("kind", String(8), nullable=False),
    Column("step", Integer, nullable=False),
    Column("sim_time_s", Float, nullable=False),
    Column("wall_time_unix_s", Float, nullable=False),
    Column("prev_hash", String(64), nullable=False),
    Column("hash", String(64), nullable=False),
    # Text, not JSON/JSONB: the exact canonical text is kept (JSONB would reorder keys), on every dialect alike.
    Column("body", Text, nullable=False),
    UniqueConstraint("mec_id", "seq", name="uq_audit_records_mec_seq"),
    Index("ix_audit_records_run", "run_id", "mec_id", "seq"),
    Index("ix_audit_records_run_kind", "run_id", "kind"),
)

runs = Table(
    "runs",
    metadata,
    Column("run_id", String(128), primary_key=True),
    Column("scenario", String(256), nullable=False),
    Column("mode", String(16), nullable=False),
    Column("seed", BigInteger, nullable=False),
    Column("manifest", Text, nullable=False),
    Column("created", DateTime(timezone=True), nullable=False),
)

RecordKey = tuple[str, int]
_SUMMARY_COLUMNS = ("run_id", "scenario", "mode", "seed", "created")


class StoreError(RuntimeError):
    """The database cannot be opened or used; the message is one line and hides any password.

    `transient` is True when retrying may succeed (connection lost, database locked): writers retry those
    and set aside only the records that fail for good.
    """

    def __init__(self, message: str, transient: bool = False) -> None:
        super().__init__(message)
        self.transient = transient


def _transient(exc: BaseException) -> bool:
    return isinstance(exc, (OperationalError, InterfaceError, DisconnectionError, PoolTimeoutError))


@dataclass(frozen=True)
class AppendResult:
    """Outcome of one append: how many records were new and how many were already stored.

    `conflicts` lists the duplicates whose content differs from the stored record: the stored one is
    kept (append-only), but a MEC re-using a sequence number for other content is worth a look.
    """

    inserted: int = 0
    duplicates: int = 0
    conflicts: tuple[RecordKey, ...] = ()


def canonical_json(record: AuditRecord) -> str:
    """The full record (hash included) as sorted-key compact JSON: the `body` column."""
    data = record.model_dump(mode="json")
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def _manifest_json(manifest: RunManifest) -> str:
    return json.dumps(manifest.model_dump(mode="json"), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def _one_line(exc: BaseException) -> str:
    # DBAPI errors carry the SQL and a help link in str(); the driver's own message is what a user needs.
    cause = exc.orig if isinstance(exc, DBAPIError) and exc.orig is not None else exc
    return " ".join(str(cause).split()) or type(cause).__name__


def _normalise_url(database_url: str) -> URL:
    url = make_url(database_url)
    if url.drivername in ("postgresql", "postgres"):
        # psycopg 3 is the driver this service ships with; plain postgresql:// would mean psycopg2.
        url = url.set(drivername="postgresql+psycopg")
    return url


def _set_sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA journal_mode=WAL")  # readers (the API) never block the writer
        cursor.execute(f"PRAGMA synchronous={SQLITE_SYNCHRONOUS}")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    finally:
        cursor.close()


def _make_engine(url: URL) -> Engine:
    backend = url.get_backend_name()
    if backend == "sqlite":
        memory = url.database in (None, "", ":memory:")
        kwargs: dict[str, Any] = {}
        if memory:
            # One shared connection, or every thread (writer, API) would see its own empty database.
            kwargs = {"poolclass": StaticPool, "connect_args": {"check_same_thread": False}}
        engine = create_engine(url, **kwargs)
        event.listen(engine, "connect", _set_sqlite_pragmas)
        return engine
    if backend == "postgresql":
        connect_args = {} if "connect_timeout" in url.query else {"connect_timeout": POSTGRES_CONNECT_TIMEOUT_S}
        return create_engine(url, pool_pre_ping=True, connect_args=connect_args)
    raise StoreError(f"unsupported database {backend!r}: use sqlite:///PATH or postgresql+psycopg://...")


class AuditStore:
    """The append-only store of audit records and run manifests.

    Thread-safe: the ingest writer appends while API requests read, each on its own pooled connection.
    """

    def __init__(self, database_url: str) -> None:
        """Open (and create if needed) the store; raises StoreError with a one-line reason on failure."""
        try:
            url = _normalise_url(database_url)
        except ArgumentError as exc:
            raise StoreError(f"cannot parse database URL: {_one_line(exc)}") from None
        self.url = url.render_as_string(hide_password=True)
        try:
            self.engine = _make_engine(url)
            # Tables are created here until migrations (Alembic) take over schema changes.
            with self.engine.begin() as conn:
                metadata.create_all(conn)
        except StoreError:
            raise
        except (SQLAlchemyError, NoSuchModuleError, ImportError, OSError) as exc:
            raise StoreError(f"cannot open database {self.url}: {_one_line(exc)}", _transient(exc)) from None
        self.dialect: str = self.engine.dialect.name
        self._insert = postgresql.insert if self.dialect == "postgresql" else sqlite.insert

    def close(self) -> None:
        """Release every pooled connection."""
        self.engine.dispose()

    def __enter__(self) -> AuditStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def append_records(self, records: Iterable[AuditRecord]) -> AppendResult:
        """Insert a batch in one transaction; records whose (mec_id, seq) or record_id is stored are skipped."""
        batch: dict[RecordKey, AuditRecord] = {}
        ids: set[str] = set()
        in_batch_duplicates = 0
        in_batch_conflicts: set[RecordKey] = set()
        for record in records:
            key = (record.mec_id, record.seq)
            # Duplicates inside one batch are resolved here (first one wins), so the database sees each key once.
            if key in batch or record.record_id in ids:
                in_batch_duplicates += 1
                if key not in batch or batch[key] != record:
                    in_batch_conflicts.add(key)
                continue
            batch[key] = record
            ids.add(record.record_id)
        if not batch:
            return AppendResult(duplicates=in_batch_duplicates, conflicts=tuple(sorted(in_batch_conflicts)))
        rows = [
            {
                "record_id": r.record_id,
                "mec_id": r.mec_id,
                "seq": r.seq,
                "run_id": r.run_id,
                "vehicle_id": r.vehicle_id,
                "kind": r.kind,
                "step": r.step,
                "sim_time_s": r.sim_time_s,
                "wall_time_unix_s": r.wall_time_unix_s,
                "prev_hash": r.prev_hash,
                "hash": r.hash,
                "body": canonical_json(r),
            }
            # Key order: concurrent writers of overlapping batches then lock rows in one order and cannot deadlock.
            for _, r in sorted(batch.items())
        ]
        # ON CONFLICT DO NOTHING (no target: both the primary key and (mec_id, seq)) never overwrites and never
        # raises, even when another writer inserts the same record concurrently; RETURNING tells what was new.
        stmt = self._insert(audit_records).on_conflict_do_nothing().returning(audit_records.c.record_id)
        try:
            with self.engine.begin() as conn:
                inserted_ids = set(conn.execute(stmt, rows).scalars())
                skipped = [r for r in batch.values() if r.record_id not in inserted_ids]
                conflicts = self._conflicts(conn, skipped) if skipped else ()
        except SQLAlchemyError as exc:
            raise StoreError(f"cannot append to {self.url}: {_one_line(exc)}", _transient(exc)) from None
        return AppendResult(
            inserted=len(inserted_ids),
            duplicates=len(skipped) + in_batch_duplicates,
            conflicts=tuple(sorted({*conflicts, *in_batch_conflicts})),
        )

    def _conflicts(self, conn: Connection, skipped: Sequence[AuditRecord]) -> tuple[RecordKey, ...]:
        # Bodies, not hashes, are compared: a record can carry a stale or forged hash.
        offered = {(r.mec_id, r.seq): canonical_json(r) for r in skipped}
        stored = conn.execute(
            select(audit_records.c.mec_id, audit_records.c.seq, audit_records.c.body).where(
                tuple_(audit_records.c.mec_id, audit_records.c.seq).in_(list(offered))
            )
        ).all()
        found = {(m, s): body for m, s, body in stored}
        # A key absent from `found` was skipped for its record_id alone: another record owns that id.
        return tuple(sorted(key for key, body in offered.items() if found.get(key) != body))

    def upsert_run(self, manifest: RunManifest) -> bool:
        """Store a run's manifest if the run is not known yet; True when it was inserted (never overwrites)."""
        stmt = (
            self._insert(runs)
            .values(
                run_id=manifest.run_id,
                scenario=manifest.scenario,
                mode=manifest.mode,
                seed=manifest.seed,
                manifest=_manifest_json(manifest),
                created=datetime.now(UTC),
            )
            .on_conflict_do_nothing()
            .returning(runs.c.run_id)
        )
        try:
            with self.engine.begin() as conn:
                return conn.execute(stmt).first() is not None
        except SQLAlchemyError as exc:
            message = f"cannot store run {manifest.run_id!r} in {self.url}: {_one_line(exc)}"
            raise StoreError(message, _transient(exc)) from None

    def count_records(self) -> int:
        """Number of audit records stored, over all runs."""
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(audit_records)).scalar_one())

    def list_runs(self) -> list[RunSummary]:
        """Every run known from a manifest or from records, by run id, with record counts per kind."""
        with self.engine.connect() as conn:
            manifests = {row.run_id: row for row in conn.execute(select(runs.c[*_SUMMARY_COLUMNS]))}
            counts = self._counts(conn, None)
        return [_summary(run_id, manifests.get(run_id), counts.get(run_id)) for run_id in sorted({*manifests, *counts})]

    def get_run(self, run_id: str) -> RunDetail | None:
        """One run with its manifest and counts; None when neither a manifest nor a record of it is stored."""
        with self.engine.connect() as conn:
            row = conn.execute(
                select(runs.c[*_SUMMARY_COLUMNS], runs.c.manifest).where(runs.c.run_id == run_id)
            ).first()
            counts = self._counts(conn, run_id).get(run_id)
        if row is None and counts is None:
            return None
        summary = _summary(run_id, row, counts)
        manifest = RunManifest.model_validate_json(row.manifest) if row is not None else None
        return RunDetail(**summary.model_dump(), manifest=manifest)

    def records(self, run_id: str) -> list[AuditRecord]:
        """A run's audit records in (mec_id, seq) order, parsed back into the wire model."""
        stmt = (
            select(audit_records.c.body)
            .where(audit_records.c.run_id == run_id)
            .order_by(audit_records.c.mec_id, audit_records.c.seq)
        )
        with self.engine.connect() as conn:
            return [AuditRecord.model_validate_json(body) for body in conn.execute(stmt).scalars()]

    @staticmethod
    def _counts(conn: Connection, run_id: str | None) -> dict[str, dict[str, int]]:
        stmt = select(audit_records.c.run_id, audit_records.c.kind, func.count()).group_by(
            audit_records.c.run_id, audit_records.c.kind
        )
        if run_id is not None:
            stmt = stmt.where(audit_records.c.run_id == run_id)
        counts: dict[str, dict[str, int]] = {}
        for rid, kind, n in conn.execute(stmt):
            counts.setdefault(rid, {})[kind] = int(n)
        return counts


def _summary(run_id: str, row: Any | None, counts: dict[str, int] | None) -> RunSummary:
    per_kind = empty_counts() | (counts or {})
    created = row.created if row is not None else None
    if created is not None and created.tzinfo is None:
        created = created.replace(tzinfo=UTC)  # SQLite hands datetimes back naive; they were stored as UTC
    return RunSummary(
        run_id=run_id,
        scenario=row.scenario if row is not None else None,
        mode=row.mode if row is not None else None,
        seed=row.seed if row is not None else None,
        created=created,
        records=sum(per_kind.values()),
        counts=per_kind,
    )
