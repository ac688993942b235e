"""Append-only audit store on SQLAlchemy Core (SQLite or PostgreSQL): rows are inserted, never changed.

The schema comes from the Alembic migrations (`cloud_audit.migrate`); the database itself refuses UPDATE and
DELETE on every table (triggers), and the indexed fields of a record are generated from its hashed body.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from mindcavs_proto import GENESIS_HASH, AuditRecord, RunManifest, RunResult, SignedCheckpoint, TelemetryFrame
from mindcavs_proto.security import Certificate, Envelope
from sqlalchemy import (
    Engine,
    LargeBinary,
    and_,
    cast,
    create_engine,
    event,
    exists,
    func,
    or_,
    select,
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

from . import migrate
from .domain.checkpoints import CheckpointJudge, check_run
from .domain.trust import Refused
from .domain.verify import ChainReport, ChainRow, body_hash_ok, merge_slices, verify_chains
from .domain.wire import RecordHead
from .models import RunDetail, RunSummary, empty_counts
from .schema import (
    audit_checkpoints,
    audit_records,
    certificates,
    chain_issues,
    quarantine,
    record_signatures,
    run_results,
    runs,
    telemetry_frames,
)

log = logging.getLogger(__name__)

# Measured with bench/bench_ingest.py (WAL, 2 cores): committing per 100 records FULL gives ~10 k rec/s against
# ~11 k for NORMAL (per record: ~1.1 k vs ~2.5 k). An audit trail should survive a power cut, so FULL it is.
SQLITE_SYNCHRONOUS = "FULL"
SQLITE_BUSY_TIMEOUT_MS = 5000  # the API reads while the writer commits; wait instead of failing "database is locked"
POSTGRES_CONNECT_TIMEOUT_S = 10  # an unreachable host must fail start-up, not hang it
EXPORT_CHUNK = 500  # rows fetched at a time while streaming an export
VERIFY_PARALLEL_MIN_RECORDS = 10_000  # shorter runs are verified in process: sharing them out costs more
VERIFY_SLICES_PER_WORKER = 2  # slices per worker process, so that one slow slice does not hold the others
MAX_DEFAULT_VERIFY_WORKERS = 4
VERIFY_CHUNK = 500  # rows fetched at a time while verifying (measured on PostgreSQL: 200..500 best, 5000 worse)

RecordKey = tuple[str, int]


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
class Issue:
    """Something wrong with a chain detected on ingest, kept in `chain_issues`.

    Kinds: `bad_hash` (a record's hash does not match its content), `bad_genesis` (seq 0 not chained to the
    genesis hash), `link_broken` (the record at `seq` does not hash to the prev_hash its successor sealed),
    `conflict` (a copy with different content was offered for a stored key and refused). `found` is the
    offending hash: the record's claimed hash, the successor's prev_hash, or the refused copy's hash.
    """

    mec_id: str
    seq: int
    kind: str
    found: str
    detail: str


@dataclass(frozen=True)
class AppendResult:
    """Outcome of one append: how many records were new and how many were already stored.

    `conflicts` lists the duplicates whose content differs from the stored record: the stored one is
    kept (append-only), but a MEC re-using a sequence number for other content is worth a look.
    `stored` are the keys now known to be stored (new or already there); `issues` what ingest detected.
    """

    inserted: int = 0
    duplicates: int = 0
    conflicts: tuple[RecordKey, ...] = ()
    stored: tuple[RecordKey, ...] = ()
    issues: tuple[Issue, ...] = ()


@dataclass(frozen=True)
class TelemetryItem:
    """A telemetry frame with the run it belongs to (the frame itself carries no run id)."""

    run_id: str
    frame: TelemetryFrame


@dataclass
class Batch:
    """What the writer stores in one transaction."""

    # Parsed records, or only their heads (domain.wire) when their bodies are given in `bodies`.
    records: list[AuditRecord | RecordHead] = field(default_factory=list)
    manifests: list[RunManifest] = field(default_factory=list)
    results: list[RunResult] = field(default_factory=list)
    frames: list[TelemetryItem] = field(default_factory=list)
    # Canonical bodies already computed (by the writer's callers, off the writer thread), by record id.
    bodies: dict[str, str] = field(default_factory=dict)
    # The verified envelope of each authentic record (stored beside it when the record is stored with that body).
    signatures: dict[RecordKey, Envelope] = field(default_factory=dict)
    quarantine: list[Refused] = field(default_factory=list)
    checkpoints: list[SignedCheckpoint] = field(default_factory=list)
    certificates: list[Certificate] = field(default_factory=list)
    # True when every record's body is known to hash to its hash (the trust checks did it): not hashed again.
    hashes_checked: bool = False

    def __len__(self) -> int:
        return (
            len(self.records) + len(self.manifests) + len(self.results) + len(self.frames)
            + len(self.quarantine) + len(self.checkpoints)
        )

    def items(self) -> list[object]:
        return [*self.manifests, *self.results, *self.frames, *self.records]


@dataclass(frozen=True)
class BatchResult:
    records: AppendResult = AppendResult()
    runs: int = 0
    results: int = 0
    frames: int = 0


def canonical_json(model: Any) -> str:
    """A model (a record: hash included) as sorted-key compact JSON: the `body` column."""
    data = model.model_dump(mode="json")
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def default_verify_workers() -> int:
    """One verification worker per CPU this process may use, up to MAX_DEFAULT_VERIFY_WORKERS."""
    return min(MAX_DEFAULT_VERIFY_WORKERS, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1)


_WORKER_STORES: dict[str, AuditStore] = {}  # in a verification worker: the store it opened, by URL


def _worker_store(database_url: str) -> AuditStore:
    store = _WORKER_STORES.get(database_url)
    if store is None:
        store = _WORKER_STORES[database_url] = AuditStore(database_url, migrate_schema=False, verify_workers=0)
    return store


def _open_worker_store(database_url: str) -> None:
    """In a verification worker, at pool start: import everything and open the database once."""
    _worker_store(database_url)


def _verify_slice(database_url: str, run_id: str, mec_id: str, low: int, high: int, deep: bool) -> ChainReport:
    """In a verification worker: one slice of a run (AuditStore._verify_in_slices)."""
    return _worker_store(database_url)._verify_rows(run_id, deep, mec_id, low, high)


def _encode(record: AuditRecord | RecordHead) -> str:
    if isinstance(record, RecordHead):  # a head only: its body must have come with it
        raise ValueError(f"record {record.mec_id}/{record.seq} was given without its body")
    return canonical_json(record)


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


def _keys_in(keys: Iterable[RecordKey]) -> Any:
    """`(mec_id, seq) IN keys` as `mec_id = m AND seq IN (...)` per MEC: SQLite scans the whole table for a
    row-value IN, but seeks the (mec_id, seq) index for this form (and so does PostgreSQL)."""
    by_mec: dict[str, list[int]] = {}
    for mec_id, seq in keys:
        by_mec.setdefault(mec_id, []).append(seq)
    c = audit_records.c
    return or_(*(and_(c.mec_id == mec_id, c.seq.in_(sorted(seqs))) for mec_id, seqs in sorted(by_mec.items())))


def _created(unix_s: float | None) -> datetime | None:
    return datetime.fromtimestamp(unix_s, UTC) if unix_s is not None else None


class _DbLookup:
    """Neighbours of a run's records in their chains, read on one connection (for verify_chains)."""

    _columns = (
        audit_records.c.mec_id,
        audit_records.c.seq,
        audit_records.c.hash,
        audit_records.c.prev_hash,
        audit_records.c.body,
        audit_records.c.run_id,
    )

    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def _one(self, stmt: Any) -> ChainRow | None:
        row = self.conn.execute(stmt.limit(1)).first()
        return ChainRow(*row) if row is not None else None

    def below(self, mec_id: str, seq: int) -> ChainRow | None:
        c = audit_records.c
        return self._one(select(*self._columns).where(c.mec_id == mec_id, c.seq < seq).order_by(c.seq.desc()))

    def above(self, mec_id: str, seq: int) -> ChainRow | None:
        c = audit_records.c
        return self._one(select(*self._columns).where(c.mec_id == mec_id, c.seq > seq).order_by(c.seq))

    def between(self, mec_id: str, low: int, high: int) -> list[ChainRow]:
        c = audit_records.c
        stmt = select(*self._columns).where(c.mec_id == mec_id, c.seq > low, c.seq < high).order_by(c.seq)
        return [ChainRow(*row) for row in self.conn.execute(stmt)]


class AuditStore:
    """The append-only store of audit records, runs, run results and telemetry.

    Thread-safe: the ingest writer appends while API requests read, each on its own pooled connection.
    """

    def __init__(self, database_url: str, *, migrate_schema: bool = True, verify_workers: int | None = None) -> None:
        """Open the store and (by default) migrate its schema to the newest revision.

        `verify_workers`: processes that verify long runs in parallel (default: one per CPU, up to 4; 0 or 1:
        verify in process).

        With `migrate_schema=False` a database that is not at the newest revision is refused. Raises StoreError
        with a one-line reason on failure.
        """
        try:
            url = _normalise_url(database_url)
        except ArgumentError as exc:
            raise StoreError(f"cannot parse database URL: {_one_line(exc)}") from None
        self.url = url.render_as_string(hide_password=True)
        self._database_url = url.render_as_string(hide_password=False)  # for the verification workers
        self.verify_workers = default_verify_workers() if verify_workers is None else verify_workers
        self._verify_pool: ProcessPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        try:
            self.engine = _make_engine(url)
            self.revision = migrate.upgrade(self.engine) if migrate_schema else migrate.current_revision(self.engine)
        except StoreError:
            raise
        except (SQLAlchemyError, NoSuchModuleError, ImportError, OSError) as exc:
            raise StoreError(f"cannot open database {self.url}: {_one_line(exc)}", _transient(exc)) from None
        head = migrate.head_revision()
        if self.revision != head:
            self.engine.dispose()
            raise StoreError(
                f"database {self.url} is at schema revision {self.revision or 'none'}, the code needs {head}: "
                "run `cloud-audit migrate` (or set AUDIT_AUTO_MIGRATE=true)"
            )
        self.dialect: str = self.engine.dialect.name
        # Other processes can open the same database (not an in-memory SQLite one).
        self._shareable = self.dialect == "postgresql" or url.database not in (None, "", ":memory:")
        self._insert = postgresql.insert if self.dialect == "postgresql" else sqlite.insert

    def close(self) -> None:
        """Release every pooled connection (and stop the verification workers)."""
        with self._pool_lock:
            if self._verify_pool is not None:
                self._verify_pool.shutdown(cancel_futures=True)
                self._verify_pool = None
        self.engine.dispose()

    def __enter__(self) -> AuditStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fail(self, what: str, exc: SQLAlchemyError) -> StoreError:
        return StoreError(f"cannot {what} in {self.url}: {_one_line(exc)}", _transient(exc))

    # --- writes ----------------------------------------------------------------------------------------------

    def write(self, batch: Batch) -> BatchResult:
        """Store a batch in one transaction (manifests, results, frames, then records); duplicates are skipped."""
        try:
            with self.engine.begin() as conn:
                new_runs = sum(self._insert_run(conn, m) for m in batch.manifests)
                new_results = sum(self._insert_result(conn, r) for r in batch.results)
                new_frames = self._insert_frames(conn, batch.frames)
                records = (
                    self._append(conn, batch.records, batch.bodies, hashes_checked=batch.hashes_checked)
                    if batch.records
                    else AppendResult()
                )
                self._insert_trust(conn, batch, records)
        except SQLAlchemyError as exc:
            raise self._fail(f"store a batch of {len(batch)} items", exc) from None
        return BatchResult(records=records, runs=new_runs, results=new_results, frames=new_frames)

    def append_records(self, records: Iterable[AuditRecord]) -> AppendResult:
        """Insert records in one transaction; records whose (mec_id, seq) or record_id is stored are skipped."""
        return self.write(Batch(records=list(records))).records

    def upsert_run(self, manifest: RunManifest) -> bool:
        """Store a run's manifest if the run is not known yet; True when it was inserted (never overwrites)."""
        return self.write(Batch(manifests=[manifest])).runs == 1

    def add_result(self, result: RunResult) -> bool:
        """Store a run's result (its metrics); False when this exact result is stored already."""
        return self.write(Batch(results=[result])).results == 1

    def add_frames(self, run_id: str, frames: Iterable[TelemetryFrame]) -> int:
        """Store telemetry frames of a run; returns how many were new (a frame per step is kept, the first)."""
        return self.write(Batch(frames=[TelemetryItem(run_id, f) for f in frames])).frames

    def _insert_trust(self, conn: Connection, batch: Batch, records: AppendResult) -> None:
        """Envelopes of the records stored with the body they sign, checkpoints, certificates, quarantine."""
        now = time.time()
        same = set(records.stored) - set(records.conflicts)
        rows = [
            {"mec_id": m, "seq": s, "envelope": env.model_dump_json(), "cert": env.cert, "stored_unix_s": now}
            for (m, s), env in sorted(batch.signatures.items())
            if (m, s) in same
        ]
        if rows:
            conn.execute(self._insert(record_signatures).on_conflict_do_nothing(), rows)
        if batch.certificates:
            conn.execute(
                self._insert(certificates).on_conflict_do_nothing(),
                [
                    {"digest": c.digest, "subject": c.subject, "role": c.role.value, "issuer": c.issuer,
                     "body": c.model_dump_json(), "stored_unix_s": now}
                    for c in {c.digest: c for c in batch.certificates}.values()
                ],
            )
        if batch.checkpoints:
            conn.execute(
                self._insert(audit_checkpoints).on_conflict_do_nothing(),
                [
                    {"mec_id": s.checkpoint.mec_id, "seq": s.checkpoint.seq, "head_hash": s.checkpoint.head_hash,
                     "count": s.checkpoint.count, "final": s.checkpoint.final, "body": s.model_dump_json(),
                     "stored_unix_s": now}
                    for s in batch.checkpoints
                ],
            )
        if batch.quarantine:
            conn.execute(
                quarantine.insert(),
                [
                    {"kind": q.kind, "mec_id": q.mec_id, "seq": q.seq, "signer": q.signer, "reason": q.reason,
                     "detail": q.detail, "body": q.body, "received_unix_s": now}
                    for q in batch.quarantine
                ],
            )

    def _insert_run(self, conn: Connection, manifest: RunManifest) -> int:
        stmt = (
            self._insert(runs)
            .values(
                run_id=manifest.run_id,
                scenario=manifest.scenario,
                mode=manifest.mode,
                seed=manifest.seed,
                manifest=canonical_json(manifest),
                created_unix_s=time.time(),
            )
            .on_conflict_do_nothing()
            .returning(runs.c.run_id)
        )
        return int(conn.execute(stmt).first() is not None)

    def _insert_result(self, conn: Connection, result: RunResult) -> int:
        body = canonical_json(result)
        stmt = (
            self._insert(run_results)
            .values(
                run_id=result.run_id,
                body_sha256=hashlib.sha256(body.encode("utf-8")).hexdigest(),
                body=body,
                stored_unix_s=time.time(),
            )
            .on_conflict_do_nothing()
            .returning(run_results.c.id)
        )
        return int(conn.execute(stmt).first() is not None)

    def _insert_frames(self, conn: Connection, items: Sequence[TelemetryItem]) -> int:
        if not items:
            return 0
        now = time.time()
        unique = {(i.run_id, i.frame.step): i for i in reversed(items)}  # first one of a step wins
        rows = [
            {
                "run_id": i.run_id,
                "step": i.frame.step,
                "sim_time_s": i.frame.sim_time_s,
                "body": canonical_json(i.frame),
                "stored_unix_s": now,
            }
            for _, i in sorted(unique.items())
        ]
        stmt = self._insert(telemetry_frames).on_conflict_do_nothing().returning(telemetry_frames.c.id)
        return len(conn.execute(stmt, rows).all())

    def _append(
        self,
        conn: Connection,
        records: Iterable[AuditRecord | RecordHead],
        known: dict[str, str] | None = None,
        hashes_checked: bool = False,
    ) -> AppendResult:
        batch: dict[RecordKey, AuditRecord | RecordHead] = {}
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
        now = time.time()
        # Key order: concurrent writers of overlapping batches then lock rows in one order and cannot deadlock.
        ordered = sorted(batch.items())
        known = known or {}
        bodies = {key: known.get(r.record_id) or _encode(r) for key, r in ordered}
        rows = [{"body": bodies[key], "stored_unix_s": now} for key, _ in ordered]
        # ON CONFLICT DO NOTHING (no target: the record id and (mec_id, seq) are both unique) never overwrites and
        # never raises, even when another writer inserts the same record concurrently; RETURNING tells what was new.
        c = audit_records.c
        stmt = self._insert(audit_records).on_conflict_do_nothing().returning(c.mec_id, c.seq)
        inserted = {(m, s) for m, s in conn.execute(stmt, rows)}
        skipped = [r for key, r in ordered if key not in inserted]
        conflicts, duplicates_stored = self._conflicts(conn, skipped, bodies) if skipped else ((), ())
        all_conflicts = tuple(sorted({*conflicts, *in_batch_conflicts}))
        issues = self._detect(conn, [batch[k] for k in sorted(inserted)], bodies, hashes_checked)
        issues += [
            Issue(m, s, "conflict", batch[(m, s)].hash, "a copy with different content was offered and refused")
            for m, s in conflicts
        ]
        if issues:
            stmt_issues = self._insert(chain_issues).on_conflict_do_nothing()
            conn.execute(
                stmt_issues,
                [
                    {
                        "mec_id": i.mec_id,
                        "seq": i.seq,
                        "kind": i.kind,
                        "found": i.found,
                        "detail": i.detail,
                        "detected_unix_s": now,
                    }
                    for i in issues
                ],
            )
        return AppendResult(
            inserted=len(inserted),
            duplicates=len(skipped) + in_batch_duplicates,
            conflicts=all_conflicts,
            stored=tuple(sorted({*inserted, *duplicates_stored, *conflicts})),
            issues=tuple(issues),
        )

    def _conflicts(
        self, conn: Connection, skipped: Sequence[AuditRecord], bodies: dict[RecordKey, str]
    ) -> tuple[tuple[RecordKey, ...], tuple[RecordKey, ...]]:
        """Of records skipped as already stored: the keys stored with other content, and those stored identically."""
        offered = {(r.mec_id, r.seq): bodies[(r.mec_id, r.seq)] for r in skipped}
        c = audit_records.c
        stored = conn.execute(select(c.mec_id, c.seq, c.body).where(_keys_in(offered))).all()
        found = {(m, s): body for m, s, body in stored}
        # Bodies, not hashes, are compared: a record can carry a stale or forged hash. A key absent from `found`
        # was skipped for its record_id alone (another record owns that id): a conflict whose key is not stored.
        conflicting = tuple(sorted(key for key, body in offered.items() if found.get(key) != body))
        same = tuple(sorted(key for key, body in offered.items() if found.get(key) == body))
        return conflicting, same

    @staticmethod
    def _detect(
        conn: Connection, new: Sequence[AuditRecord | RecordHead], bodies: dict[RecordKey, str], hashes_checked: bool
    ) -> list[Issue]:
        """Hash and prev_hash links of newly inserted records, against their stored neighbours."""
        issues: list[Issue] = []
        if not new:
            return issues
        for r in new:
            if not hashes_checked and not body_hash_ok(bodies[(r.mec_id, r.seq)], r.hash):
                issues.append(Issue(r.mec_id, r.seq, "bad_hash", r.hash, "the hash does not match the content"))
            if r.seq == 0 and r.prev_hash != GENESIS_HASH:
                issues.append(Issue(r.mec_id, 0, "bad_genesis", r.prev_hash, "seq 0 does not follow the genesis hash"))
        mine = {(r.mec_id, r.seq): (r.hash, r.prev_hash) for r in new}
        wanted = {(m, s + d) for m, s in mine for d in (-1, 1) if s + d >= 0} - set(mine)
        known = dict(mine)
        if wanted:
            c = audit_records.c
            stmt = select(c.mec_id, c.seq, c.hash, c.prev_hash).where(_keys_in(wanted))
            known.update({(m, s): (h, p) for m, s, h, p in conn.execute(stmt)})
        links = {(m, s) for m, s in mine if (m, s - 1) in known} | {(m, s + 1) for m, s in mine if (m, s + 1) in known}
        for m, s in sorted(links):
            lower_hash, upper_prev = known[(m, s - 1)][0], known[(m, s)][1]
            if lower_hash != upper_prev:
                detail = f"hash {lower_hash} differs from prev_hash {upper_prev} sealed in seq {s}"
                issues.append(Issue(m, s - 1, "link_broken", upper_prev, detail))
        return issues

    # --- reads -----------------------------------------------------------------------------------------------

    def count_records(self) -> int:
        """Number of audit records stored, over all runs."""
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(audit_records)).scalar_one())

    def seq_islands(self) -> list[tuple[str, int, int]]:
        """The stored sequence numbers of every MEC as gap-free ranges (mec_id, first, last)."""
        c = audit_records.c
        numbered = select(
            c.mec_id, c.seq, (c.seq - func.row_number().over(partition_by=c.mec_id, order_by=c.seq)).label("grp")
        ).subquery()
        stmt = (
            select(numbered.c.mec_id, func.min(numbered.c.seq), func.max(numbered.c.seq))
            .group_by(numbered.c.mec_id, numbered.c.grp)
            .order_by(numbered.c.mec_id, func.min(numbered.c.seq))
        )
        with self.engine.connect() as conn:
            return [(m, int(a), int(b)) for m, a, b in conn.execute(stmt)]

    def issue_counts(self) -> dict[str, int]:
        """Issues detected on ingest so far, by kind."""
        stmt = select(chain_issues.c.kind, func.count()).group_by(chain_issues.c.kind)
        with self.engine.connect() as conn:
            return {kind: int(n) for kind, n in conn.execute(stmt)}

    def issues(self, mec_id: str | None = None) -> list[Issue]:
        """Every issue detected on ingest (of one MEC), by mec_id and seq."""
        c = chain_issues.c
        stmt = select(c.mec_id, c.seq, c.kind, c.found, c.detail).order_by(c.mec_id, c.seq, c.kind, c.id)
        if mec_id is not None:
            stmt = stmt.where(c.mec_id == mec_id)
        with self.engine.connect() as conn:
            return [Issue(m, int(s), k, f, d) for m, s, k, f, d in conn.execute(stmt)]

    def record_hash(self, mec_id: str, seq: int) -> str | None:
        """The stored hash of one chain position."""
        c = audit_records.c
        with self.engine.connect() as conn:
            return conn.execute(select(c.hash).where(c.mec_id == mec_id, c.seq == seq)).scalar_one_or_none()

    def _run_known(self, conn: Connection, run_id: str) -> bool:
        found = or_(
            *(
                exists().where(table.c.run_id == run_id)
                for table in (runs, audit_records, telemetry_frames, run_results)
            )
        )
        return bool(conn.execute(select(found)).scalar_one())

    def run_known(self, run_id: str) -> bool:
        """Whether anything of the run is stored: manifest, records, telemetry or result."""
        with self.engine.connect() as conn:
            return self._run_known(conn, run_id)

    def list_runs(self) -> list[RunSummary]:
        """Every run known from a manifest, records, telemetry or result, by run id, with record counts per kind."""
        with self.engine.connect() as conn:
            manifests = {row.run_id: row for row in conn.execute(select(*_summary_columns()))}
            counts = self._counts(conn, None)
            others = set(conn.execute(select(telemetry_frames.c.run_id).distinct()).scalars())
            others |= set(conn.execute(select(run_results.c.run_id).distinct()).scalars())
        ids = sorted({*manifests, *counts, *others})
        return [_summary(run_id, manifests.get(run_id), counts.get(run_id)) for run_id in ids]

    def get_run(self, run_id: str) -> RunDetail | None:
        """One run with its manifest, latest result and counts; None when nothing of it is stored."""
        with self.engine.connect() as conn:
            if not self._run_known(conn, run_id):
                return None
            row = conn.execute(select(*_summary_columns(), runs.c.manifest).where(runs.c.run_id == run_id)).first()
            counts = self._counts(conn, run_id).get(run_id)
            result = conn.execute(
                select(run_results.c.body)
                .where(run_results.c.run_id == run_id)
                .order_by(run_results.c.id.desc())
                .limit(1)
            ).scalar_one_or_none()
            frames = conn.execute(
                select(func.count()).select_from(telemetry_frames).where(telemetry_frames.c.run_id == run_id)
            ).scalar_one()
        summary = _summary(run_id, row, counts)
        return RunDetail(
            **summary.model_dump(),
            manifest=RunManifest.model_validate_json(row.manifest) if row is not None else None,
            metrics=RunResult.model_validate_json(result) if result is not None else None,
            telemetry_frames=int(frames),
        )

    def dt_s(self, run_id: str) -> float | None:
        """The run's step from its manifest, if the manifest is stored."""
        with self.engine.connect() as conn:
            body = conn.execute(select(runs.c.manifest).where(runs.c.run_id == run_id)).scalar_one_or_none()
        return RunManifest.model_validate_json(body).dt_s if body is not None else None

    def records(self, run_id: str) -> list[AuditRecord]:
        """A run's audit records in (mec_id, seq) order, parsed back into the wire model."""
        c = audit_records.c
        stmt = select(c.body).where(c.run_id == run_id).order_by(c.mec_id, c.seq)
        with self.engine.connect() as conn:
            return [AuditRecord.model_validate_json(body) for body in conn.execute(stmt).scalars()]

    def record_page(
        self,
        run_id: str,
        *,
        vehicle_id: str | None = None,
        kind: str | None = None,
        from_s: float | None = None,
        to_s: float | None = None,
        limit: int = 100,
        offset: int = 0,
    ) -> tuple[int, list[AuditRecord]]:
        """(total matching, one page) of a run's records, filtered, in (mec_id, seq) order; times inclusive."""
        c = audit_records.c
        where = [c.run_id == run_id]
        if vehicle_id is not None:
            where.append(c.vehicle_id == vehicle_id)
        if kind is not None:
            where.append(c.kind == kind)
        if from_s is not None:
            where.append(c.sim_time_s >= from_s)
        if to_s is not None:
            where.append(c.sim_time_s <= to_s)
        with self.engine.connect() as conn:
            total = conn.execute(select(func.count()).select_from(audit_records).where(*where)).scalar_one()
            bodies = conn.execute(
                select(c.body).where(*where).order_by(c.mec_id, c.seq).limit(limit).offset(offset)
            ).scalars()
            return int(total), [AuditRecord.model_validate_json(b) for b in bodies]

    def get_record(self, record_id: str) -> AuditRecord | None:
        """One record by its id."""
        c = audit_records.c
        with self.engine.connect() as conn:
            body = conn.execute(select(c.body).where(c.record_id == record_id)).scalar_one_or_none()
        return AuditRecord.model_validate_json(body) if body is not None else None

    def vehicle_records(self, run_id: str, vehicle_id: str) -> list[AuditRecord]:
        """Every record of one vehicle in a run, in (mec_id, seq) order."""
        c = audit_records.c
        stmt = select(c.body).where(c.run_id == run_id, c.vehicle_id == vehicle_id).order_by(c.mec_id, c.seq)
        with self.engine.connect() as conn:
            return [AuditRecord.model_validate_json(b) for b in conn.execute(stmt).scalars()]

    def telemetry_page(
        self,
        run_id: str,
        *,
        from_s: float | None = None,
        to_s: float | None = None,
        limit: int = 10_000,
        offset: int = 0,
    ) -> tuple[int, list[TelemetryFrame]]:
        """(total matching, one page) of a run's telemetry frames in step order; times inclusive."""
        c = telemetry_frames.c
        where = [c.run_id == run_id]
        if from_s is not None:
            where.append(c.sim_time_s >= from_s)
        if to_s is not None:
            where.append(c.sim_time_s <= to_s)
        with self.engine.connect() as conn:
            total = conn.execute(select(func.count()).select_from(telemetry_frames).where(*where)).scalar_one()
            bodies = conn.execute(select(c.body).where(*where).order_by(c.step).limit(limit).offset(offset)).scalars()
            return int(total), [TelemetryFrame.model_validate_json(b) for b in bodies]

    def frame_at(self, run_id: str, t_s: float, slack_s: float = 1e-9) -> TelemetryFrame | None:
        """The run's last telemetry frame at or before `t_s`."""
        c = telemetry_frames.c
        stmt = (
            select(c.body)
            .where(c.run_id == run_id, c.sim_time_s <= t_s + slack_s)
            .order_by(c.sim_time_s.desc(), c.step.desc())
            .limit(1)
        )
        with self.engine.connect() as conn:
            body = conn.execute(stmt).scalar_one_or_none()
        return TelemetryFrame.model_validate_json(body) if body is not None else None

    def vehicle_known(self, run_id: str, vehicle_id: str) -> bool:
        """Whether the run has records of the vehicle, or the vehicle in its manifest's scenario or telemetry."""
        c = audit_records.c
        with self.engine.connect() as conn:
            if conn.execute(select(c.id).where(c.run_id == run_id, c.vehicle_id == vehicle_id).limit(1)).first():
                return True
            manifest = conn.execute(select(runs.c.manifest).where(runs.c.run_id == run_id)).scalar_one_or_none()
            if manifest is not None:
                spec = RunManifest.model_validate_json(manifest).scenario_spec
                if any(v.vehicle_id == vehicle_id for v in spec.vehicles):
                    return True
            first = conn.execute(
                select(telemetry_frames.c.body).where(telemetry_frames.c.run_id == run_id).limit(1)
            ).scalar_one_or_none()
        return first is not None and any(
            v.vehicle_id == vehicle_id for v in TelemetryFrame.model_validate_json(first).vehicles
        )

    def verify_run(self, run_id: str, deep: bool = False, roots: Iterable[Certificate] = ()) -> ChainReport:
        """Re-hash every record of a run and check every link and gap of its chains (see domain.verify), then
        check the chains against their MECs' signed checkpoints under the trusted `roots` (domain.checkpoints)."""
        c = audit_records.c
        report = self._verify_in_slices(run_id, deep) or self._verify_rows(run_id, deep)
        with self.engine.connect() as conn:
            judge = CheckpointJudge(list(roots), self._certificates(conn))
            checkpoints = {ch.mec_id: self._run_checkpoints(conn, ch.mec_id, run_id) for ch in report.chains}
            finished = conn.execute(
                select(run_results.c.id).where(run_results.c.run_id == run_id).limit(1)
            ).first() is not None

            def stored_hash(mec_id: str, seq: int) -> str | None:
                return conn.execute(select(c.hash).where(c.mec_id == mec_id, c.seq == seq)).scalar_one_or_none()

            def stored_hashes(mec_id: str, seqs: list[int]) -> dict[int, str]:
                found: dict[int, str] = {}
                for i in range(0, len(seqs), VERIFY_CHUNK):
                    stmt = select(c.seq, c.hash).where(c.mec_id == mec_id, c.seq.in_(seqs[i : i + VERIFY_CHUNK]))
                    found.update({int(q): h for q, h in conn.execute(stmt)})
                return found

            def stored_count(mec_id: str, seq: int) -> int:
                stmt = select(func.count()).select_from(audit_records).where(c.mec_id == mec_id, c.seq <= seq)
                return int(conn.execute(stmt).scalar_one())

            def last_signature_ok(mec_id: str, seq: int) -> bool:
                env = self._envelope(conn, mec_id, seq)
                h = stored_hash(mec_id, seq)
                return h is not None and judge.record_ok(env, h, mec_id)

            found = check_run(report.chains, checkpoints, judge, stored_hashes, stored_count, last_signature_ok,
                              finished)
        report.problems = sorted({*report.problems, *found.problems})
        report.checkpoints = found.findings
        bad = {p.mec_id for p in report.problems}
        report.authenticated = {m: ok and m not in bad for m, ok in found.authenticated.items()}
        return report

    def _verify_rows(
        self, run_id: str, deep: bool, mec_id: str | None = None, low: int = 0, high: int | None = None
    ) -> ChainReport:
        """domain.verify over a run's rows (or one chain's rows with low <= seq <= high), in this process."""
        c = audit_records.c
        where = [c.run_id == run_id]
        if mec_id is not None:
            where += [c.mec_id == mec_id, c.seq >= low] + ([c.seq <= high] if high is not None else [])
        stmt = (
            select(c.mec_id, c.seq, c.hash, c.prev_hash, self._body_bytes(), c.run_id)
            .where(*where)
            .order_by(c.mec_id, c.seq)
        )
        # Two connections: one streams the run's rows while the other looks up neighbours.
        with self.engine.connect() as rows_conn, self.engine.connect() as lookup_conn:
            if self.engine.dialect.name == "postgresql":
                # The rows come in (mec_id, seq) order from an index. Before the table's statistics exist (right
                # after a run's ingest, until autovacuum analyses it) the planner expects a few rows and sorts
                # them instead: on disk, 106 ms for 20,000 records against 21 ms by the index.
                rows_conn.exec_driver_sql("SET LOCAL enable_sort = off")
            result = rows_conn.execution_options(yield_per=VERIFY_CHUNK).execute(stmt)
            rows = (ChainRow._make(row) for chunk in result.partitions() for row in chunk)
            return verify_chains(rows, _DbLookup(lookup_conn), deep=deep)

    def _verify_in_slices(self, run_id: str, deep: bool) -> ChainReport | None:
        """A long run verified by the worker processes, a slice of seqs each; None to verify it in process.

        Hashing is the cost of verification (~10 µs per record here) and holds the interpreter: only
        processes verify on several cores at once. Slices are cut only through chains with no gap inside
        the run, where each slice's neighbours are its sibling slices' rows (domain.verify.merge_slices).
        """
        if self.verify_workers < 2 or not self._shareable:
            return None
        c = audit_records.c
        with self.engine.connect() as conn:
            stmt = (
                select(c.mec_id, func.min(c.seq), func.max(c.seq), func.count())
                .where(c.run_id == run_id)
                .group_by(c.mec_id)
                .order_by(c.mec_id)
            )
            chains = [(m, int(lo), int(hi), int(n)) for m, lo, hi, n in conn.execute(stmt)]
        total = sum(n for *_, n in chains)
        if total < VERIFY_PARALLEL_MIN_RECORDS or any(hi - lo + 1 != n for _, lo, hi, n in chains):
            return None
        per_slice = -(-total // (self.verify_workers * VERIFY_SLICES_PER_WORKER))
        slices = [(m, a, min(a + per_slice - 1, hi)) for m, lo, hi, _ in chains for a in range(lo, hi + 1, per_slice)]
        try:
            pool = self.start_verify_workers()
            futures = [pool.submit(_verify_slice, self._database_url, run_id, m, a, b, deep) for m, a, b in slices]
            parts = [(m, a, b, f.result()) for (m, a, b), f in zip(slices, futures, strict=True)]
        except (BrokenProcessPool, OSError, RuntimeError) as exc:  # verified in process instead: slower, same answer
            log.warning("verification workers unavailable (%s): verifying run %s in process", _one_line(exc), run_id)
            with self._pool_lock:
                if self._verify_pool is not None:
                    self._verify_pool.shutdown(wait=False, cancel_futures=True)
                self._verify_pool = None
            return None
        return merge_slices(parts)

    @property
    def verify_workers_running(self) -> bool:
        """Whether the verification worker processes are up (they start with the first long verification)."""
        return self._verify_pool is not None

    def start_verify_workers(self) -> ProcessPoolExecutor:
        """The processes long verifications are shared out to, started (and their imports done) on first use."""
        with self._pool_lock:
            if self._verify_pool is None:
                # spawn, not fork: the service's other threads (Zenoh, the writer, the API) must not be copied
                # into a child mid-operation.
                pool = ProcessPoolExecutor(self.verify_workers, mp_context=multiprocessing.get_context("spawn"))
                try:
                    for started in [pool.submit(_open_worker_store, self._database_url)
                                    for _ in range(self.verify_workers)]:
                        started.result()
                except BaseException:
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
                self._verify_pool = pool
            return self._verify_pool

    def _body_bytes(self) -> Any:
        """The body column for hashing: UTF-8 bytes from SQLite (no copy per row), text from PostgreSQL.

        PostgreSQL sends bytea hex-encoded in the text protocol: reading `convert_to(body, 'UTF8')` took 16.8 µs
        a row against 5.3 µs for the text itself (20,000 rows of 1.4 kB), which the hash check encodes (~1 µs).
        """
        body = audit_records.c.body
        if self.engine.dialect.name == "postgresql":
            return body
        return cast(body, LargeBinary)

    @staticmethod
    def _certificates(conn: Connection) -> list[Certificate]:
        return [Certificate.model_validate_json(b) for b in conn.execute(select(certificates.c.body)).scalars()]

    @staticmethod
    def _run_checkpoints(conn: Connection, mec_id: str, run_id: str) -> list[SignedCheckpoint]:
        k = audit_checkpoints.c
        bodies = conn.execute(select(k.body).where(k.mec_id == mec_id).order_by(k.seq)).scalars()
        signed = [SignedCheckpoint.model_validate_json(b) for b in bodies]
        return [s for s in signed if s.checkpoint.run_id == run_id]

    @staticmethod
    def _envelope(conn: Connection, mec_id: str, seq: int) -> Envelope | None:
        r = record_signatures.c
        body = conn.execute(
            select(r.envelope).where(r.mec_id == mec_id, r.seq == seq)
        ).scalar_one_or_none()
        return Envelope.model_validate_json(body) if body is not None else None

    def signed_seqs(self, mec_id: str) -> list[int]:
        """Sequence numbers of a MEC's records stored with a verified envelope."""
        r = record_signatures.c
        with self.engine.connect() as conn:
            return [int(s) for s in conn.execute(select(r.seq).where(r.mec_id == mec_id).order_by(r.seq)).scalars()]

    def quarantined(self, mec_id: str | None = None) -> list[Refused]:
        """What was refused (forged, unsigned, or not its MEC's), oldest first: kept apart, never in a chain."""
        q = quarantine.c
        stmt = select(q.kind, q.mec_id, q.seq, q.signer, q.reason, q.detail, q.body).order_by(q.id)
        if mec_id is not None:
            stmt = stmt.where(q.mec_id == mec_id)
        with self.engine.connect() as conn:
            return [Refused(*row) for row in conn.execute(stmt)]

    def quarantine_counts(self) -> dict[str, int]:
        """Refused messages by reason."""
        q = quarantine.c
        with self.engine.connect() as conn:
            return {r: int(n) for r, n in conn.execute(select(q.reason, func.count()).group_by(q.reason))}

    def checkpoint_count(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(audit_checkpoints)).scalar_one())

    def export_lines(self, run_id: str) -> Iterator[str]:
        """The run as JSON lines: a header, the manifest, the result, every record (verbatim), every frame."""
        with self.engine.connect() as conn:
            detail = self.get_run(run_id)
            header = {
                "type": "header",
                "format": "mindcavs-audit-export",
                "version": 1,
                "run_id": run_id,
                "records": detail.records if detail else 0,
                "telemetry_frames": detail.telemetry_frames if detail else 0,
                "exported_unix_s": time.time(),
            }
            yield json.dumps(header, sort_keys=True, separators=(",", ":")) + "\n"
            manifest = conn.execute(select(runs.c.manifest).where(runs.c.run_id == run_id)).scalar_one_or_none()
            if manifest is not None:
                yield f'{{"type":"manifest","manifest":{manifest}}}\n'
            for body in conn.execute(
                select(run_results.c.body).where(run_results.c.run_id == run_id).order_by(run_results.c.id)
            ).scalars():
                yield f'{{"type":"result","result":{body}}}\n'
            c = audit_records.c
            # Record bodies are written as stored: each line still verifies with mindcavs_proto.compute_hash.
            records = conn.execution_options(yield_per=EXPORT_CHUNK).execute(
                select(c.body).where(c.run_id == run_id).order_by(c.mec_id, c.seq)
            )
            for body in records.scalars():
                yield f'{{"type":"record","record":{body}}}\n'
            t = telemetry_frames.c
            frames = conn.execution_options(yield_per=EXPORT_CHUNK).execute(
                select(t.body).where(t.run_id == run_id).order_by(t.step)
            )
            for body in frames.scalars():
                yield f'{{"type":"telemetry","frame":{body}}}\n'

    @staticmethod
    def _counts(conn: Connection, run_id: str | None) -> dict[str, dict[str, int]]:
        c = audit_records.c
        stmt = select(c.run_id, c.kind, func.count()).group_by(c.run_id, c.kind)
        if run_id is not None:
            stmt = stmt.where(c.run_id == run_id)
        counts: dict[str, dict[str, int]] = {}
        for rid, kind, n in conn.execute(stmt):
            counts.setdefault(rid, {})[kind] = int(n)
        return counts


def _summary_columns() -> tuple[Any, ...]:
    return (runs.c.run_id, runs.c.scenario, runs.c.mode, runs.c.seed, runs.c.created_unix_s)


def _summary(run_id: str, row: Any | None, counts: dict[str, int] | None) -> RunSummary:
    per_kind = empty_counts() | (counts or {})
    return RunSummary(
        run_id=run_id,
        scenario=row.scenario if row is not None else None,
        mode=row.mode if row is not None else None,
        seed=row.seed if row is not None else None,
        created=_created(row.created_unix_s) if row is not None else None,
        records=sum(per_kind.values()),
        counts=per_kind,
    )
