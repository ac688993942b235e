"""`mindcavs bench audit`: audit-store ingest (SQLite and PostgreSQL, durable batched commits) and chain verification.

This benchmark imports the `cloud_audit` service in process (store, writer, verification); it starts no
process. PostgreSQL is used through throw-away schemas of the given database, dropped afterwards.

Each figure is the best of `--repeat` runs (the machine is shared: the best run is the one least disturbed),
with the median beside it; `cpu_rec_per_s` divides by this process's CPU time instead of wall time, which
other processes on the machine hardly change (for SQLite that is all the work; PostgreSQL's server process
is not counted in it).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Annotated, Any

import typer

from ._bench import attach, machine

TARGET_INGEST_REC_PER_S = 5_000  # the ingest rate the audit store is built to sustain
TARGET_VERIFY_REC_PER_S = 100_000
RUN_ID = "bench-audit"


def _rate(n: int, seconds: float) -> float:
    return round(n / seconds, 1) if seconds > 0 else float("inf")


def _best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The fastest of several runs of one measurement, with the median rate of all of them."""
    best = max(runs, key=lambda r: r["rec_per_s"])
    return {**best, "runs": len(runs), "median_rec_per_s": round(statistics.median(r["rec_per_s"] for r in runs), 1)}


def _records(n: int) -> list[Any]:
    from cloud_audit.samples import sample_records

    return sample_records(RUN_ID, n, mec_id="mec-bench")


def bench_writer(url: str, records: list[Any], batch_size: int, flush_interval_s: float) -> dict[str, Any]:
    """Records per second through the service's writer: first submit() to stop() having committed the last."""
    from cloud_audit.store import AuditStore
    from cloud_audit.writer import AuditWriter

    with AuditStore(url) as store:
        writer = AuditWriter(store, batch_size=batch_size, flush_interval_s=flush_interval_s)
        writer.start()
        started, cpu_started = time.perf_counter(), time.process_time()
        for record in records:
            writer.submit(record)
        writer.stop(timeout_s=600)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
        stats = writer.stats
    if stats.inserted != len(records):
        raise RuntimeError(f"only {stats.inserted} of {len(records)} records stored: the database was not empty")
    return {
        "batch_size": batch_size,
        "flush_interval_s": flush_interval_s,
        "records": len(records),
        "transactions": stats.batches,
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(len(records), elapsed),
        "cpu_rec_per_s": _rate(len(records), cpu),
    }


def bench_verify(url: str, records: int, deep: bool) -> dict[str, Any]:
    """Records per second of a whole run's chain verification (read, re-hash, links, gaps)."""
    from cloud_audit.store import AuditStore

    with AuditStore(url) as store:
        started, cpu_started = time.perf_counter(), time.process_time()
        report = store.verify_run(RUN_ID, deep=deep)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
    if not report.ok or report.records != records:
        raise RuntimeError(f"verification failed on a sound chain: {report.problems[:3]}")
    return {
        "deep": deep,
        "records": report.records,
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(records, elapsed),
        "cpu_rec_per_s": _rate(records, cpu),
    }


def bench_engine(new_url: Any, records: list[Any], batches: tuple[int, ...], flush: float, repeat: int) -> dict:
    """Ingest `repeat` times per batch size, each into a fresh store from `new_url()`; verify the last store."""
    out: dict[str, Any] = {"ingest": {}, "verify": {}}
    url = ""
    for batch in batches:
        runs = []
        for _ in range(repeat):
            url = new_url()
            runs.append(bench_writer(url, records, batch, flush))
        out["ingest"][f"writer_batch_{batch}"] = _best(runs)
    out["verify"]["fast"] = _best([bench_verify(url, len(records), deep=False) for _ in range(repeat)])
    out["verify"]["deep"] = _best([bench_verify(url, len(records), deep=True)])
    return out


def bench_sqlite(records: list[Any], batches: tuple[int, ...], flush: float, repeat: int) -> dict[str, Any]:
    from cloud_audit.store import SQLITE_SYNCHRONOUS

    with tempfile.TemporaryDirectory(prefix="bench-audit-") as tmp:
        made = iter(range(1_000_000))
        out = bench_engine(
            lambda: f"sqlite:///{Path(tmp) / f'audit-{next(made)}.sqlite'}", records, batches, flush, repeat
        )
    out["settings"] = {"journal_mode": "WAL", "synchronous": SQLITE_SYNCHRONOUS}
    return out


def bench_postgres(base_url: str, records: list[Any], batches: tuple[int, ...], flush: float, repeat: int) -> dict:
    """The same on PostgreSQL, each store in a schema of its own (all dropped afterwards)."""
    try:
        import psycopg
        from sqlalchemy.engine import make_url

        url = make_url(base_url)
        admin = psycopg.connect(
            host=url.host or "127.0.0.1",
            port=url.port or 5432,
            user=url.username or "postgres",
            password=url.password,
            dbname=url.database or "postgres",
            connect_timeout=3,
            autocommit=True,
        )
    except Exception as exc:  # no server: the benchmark says so instead of failing
        return {"skipped": f"PostgreSQL unreachable at {base_url}: {' '.join(str(exc).split())}"}
    schemas: list[str] = []

    def new_url() -> str:
        schema = f"bench_audit_{uuid.uuid4().hex[:10]}"
        admin.execute(f'CREATE SCHEMA "{schema}"')
        schemas.append(schema)
        store_url = url.set(drivername="postgresql+psycopg").update_query_dict({"options": f"-csearch_path={schema}"})
        return store_url.render_as_string(hide_password=False)

    try:
        out = bench_engine(new_url, records, batches, flush, repeat)
        out["server"] = admin.execute("SHOW server_version").fetchone()[0]
        out["settings"] = {"synchronous_commit": admin.execute("SHOW synchronous_commit").fetchone()[0]}
    finally:
        for schema in schemas:
            admin.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        admin.close()
    return out


def audit(
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    records: Annotated[int, typer.Option(min=100, help="records ingested and verified per engine")] = 20_000,
    postgres_url: Annotated[
        str, typer.Option(help="PostgreSQL database for a throw-away schema ('' skips PostgreSQL)")
    ] = "postgresql://postgres@127.0.0.1:5432/test",
    batch: Annotated[list[int] | None, typer.Option(help="writer batch sizes to measure (repeatable)")] = None,
    repeat: Annotated[int, typer.Option(min=1, help="runs of each measurement; the best is reported")] = 3,
) -> None:
    """Ingest records/s on SQLite and PostgreSQL (durable batched commits) and chain verification records/s."""
    batches = tuple(batch or (100, 500))
    flush_interval_s = 0.2  # the service default: a batch is committed when full or 0.2 s old
    sample = _records(records)
    from cloud_audit.store import canonical_json

    result: dict[str, Any] = {
        "records": records,
        "record_bytes": round(sum(len(canonical_json(r)) for r in sample[:200]) / min(200, records)),
        "sqlite": bench_sqlite(sample, batches, flush_interval_s, repeat),
        "postgresql": bench_postgres(postgres_url, sample, batches, flush_interval_s, repeat)
        if postgres_url
        else {"skipped": "no --postgres-url"},
    }
    default = f"writer_batch_{batches[0]}"
    summary: dict[str, Any] = {}
    for engine in ("sqlite", "postgresql"):
        if "ingest" in result[engine]:
            summary[f"{engine}_ingest_rec_per_s"] = result[engine]["ingest"][default]["rec_per_s"]
            summary[f"{engine}_verify_rec_per_s"] = result[engine]["verify"]["fast"]["rec_per_s"]
    summary["targets"] = {"ingest_rec_per_s": TARGET_INGEST_REC_PER_S, "verify_rec_per_s": TARGET_VERIFY_REC_PER_S}
    result["summary"] = summary
    result["machine"] = machine()
    typer.echo(json.dumps(result) if json_out else json.dumps(result, indent=2))


def register(app: typer.Typer) -> None:
    """Add `mindcavs bench audit`."""
    attach(app).command("audit")(audit)
