"""`mindcavs bench audit`: audit-store ingest (SQLite and PostgreSQL, durable batched commits) and chain verification.

This benchmark imports the `cloud_audit` service in process (store, writer, verification); it starts no
process. PostgreSQL is used through throw-away schemas of the given database, dropped afterwards.

Ingest starts from the bytes an arbiter publishes and goes through the ingest's own decoding
(`cloud_audit.domain.wire`), the writer and the store. With signatures (the default, as the service runs
with a trust bundle) every record comes in its MEC's envelope and the writer authenticates it before storing
(domain.trust: one signature check per linked run of a batch, plus each envelope's signer and role), and the
run ends with the MEC's signed final checkpoint, which verification checks (signature, and that the stored
chain reaches it). Signing and encoding happen before the clock starts: they are the arbiter's work.

Each figure is the best of `--repeat` runs (the machine is shared: the best run is the one least disturbed),
with the median beside it; ingest's `cpu_rec_per_s` divides by this process's CPU time instead of wall time,
which other processes on the machine hardly change (for SQLite that is all the work; PostgreSQL's server
process is not counted in it). Verification of a long run is shared out to worker processes (their CPU time
is not this process's), so it is reported by wall time only, beside the same verification in one process.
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


def bench_writer(
    url: str,
    messages: list[bytes],
    batch_size: int,
    flush_interval_s: float,
    trust: Any = None,
    checkpoints: list[bytes] = (),
) -> dict[str, Any]:
    """Records per second through the service's ingest path: from the first message's bytes (as they come off
    Zenoh: decoded as the ingest decodes them) to stop() having committed the last.

    With `trust` (a SampleTrust) the messages are signed records, authenticated on ingest, followed by the
    MEC's signed `checkpoints`.
    """
    from cloud_audit.domain.wire import decode_record_message
    from cloud_audit.store import AuditStore
    from cloud_audit.writer import AuditWriter
    from mindcavs_proto import SignedCheckpoint
    from mindcavs_proto.codec import decode

    with AuditStore(url) as store:
        writer = AuditWriter(store, batch_size=batch_size, flush_interval_s=flush_interval_s,
                             verifier=trust.verifier() if trust is not None else None)
        writer.start()
        started, cpu_started = time.perf_counter(), time.process_time()
        for raw in messages:
            writer.submit(decode_record_message(raw, unparsed_ok=trust is not None))
        for raw in checkpoints:
            writer.submit(decode(SignedCheckpoint, raw))
        writer.stop(timeout_s=600)
        elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
        stats = writer.stats
    expected = len(messages)
    if stats.inserted != expected or stats.quarantined:
        raise RuntimeError(f"only {stats.inserted} of {expected} records stored ({stats.quarantined} quarantined)")
    return {
        "batch_size": batch_size,
        "flush_interval_s": flush_interval_s,
        "records": expected,
        "signed": trust is not None,
        "transactions": stats.batches,
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(expected, elapsed),
        "cpu_rec_per_s": _rate(expected, cpu),
    }


def bench_verify(url: str, records: int, deep: bool, trust: Any = None, workers: int | None = None) -> dict[str, Any]:
    """Records per second of a whole run's chain verification (read, re-hash, links, gaps; with `trust` also the
    checkpoints' signatures and that the chain reaches them), as the service verifies: long runs in slices by
    its worker processes (`workers`: the service's default), started before the clock as the service does."""
    from cloud_audit.store import AuditStore

    roots = [trust.root.certificate] if trust is not None else []
    with AuditStore(url, verify_workers=workers) as store:
        if store.verify_workers > 1:
            store.start_verify_workers()
        started = time.perf_counter()
        report = store.verify_run(RUN_ID, deep=deep, roots=roots)
        elapsed = time.perf_counter() - started
        used = store.verify_workers if store.verify_workers_running else 1
    if not report.ok or report.records != records:
        raise RuntimeError(f"verification failed on a sound chain: {report.problems[:3]}")
    if trust is not None and not all(report.authenticated.values()):
        raise RuntimeError("a signed chain did not verify as authenticated")
    return {
        "deep": deep,
        "signed": trust is not None,
        "processes": used,
        "checkpoints": len(report.checkpoints),
        "records": report.records,
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(records, elapsed),
    }


def bench_engine(
    new_url: Any, records: list[Any], batches: tuple[int, ...], flush: float, repeat: int, trust: Any = None
) -> dict:
    """Ingest `repeat` times per batch size, each into a fresh store from `new_url()`; verify the last store."""
    out: dict[str, Any] = {"ingest": {}, "verify": {}}
    url = ""
    from cloud_audit.store import canonical_json
    from mindcavs_proto.audit import signed_record_bytes
    from mindcavs_proto.codec import encode

    # The messages as an arbiter publishes them: each record's stored form (in its envelope when signed).
    bodies = [canonical_json(r).encode("utf-8") for r in records]
    items, checkpoint_items = bodies, []
    if trust is not None:
        from cloud_audit.samples import sign_checkpoint, sign_records

        # as the arbiter does by default: a checkpoint every 100 records, and the final one
        signed = [signed_record_bytes(s.envelope, b) for s, b in zip(sign_records(records, trust.mec), bodies,
                                                                      strict=True)]
        checkpoints = [*(sign_checkpoint(r, trust.mec) for r in records[99::100]),
                       sign_checkpoint(records[-1], trust.mec, final=True)]
        items, checkpoint_items = signed, [encode(c) for c in checkpoints]
    for batch in batches:
        runs = []
        for _ in range(repeat):
            url = new_url()
            runs.append(bench_writer(url, items, batch, flush, trust, checkpoint_items))
        out["ingest"][f"writer_batch_{batch}"] = _best(runs)
    out["verify"]["fast"] = _best([bench_verify(url, len(records), False, trust) for _ in range(repeat)])
    out["verify"]["fast_in_process"] = _best([bench_verify(url, len(records), False, trust, 0) for _ in range(repeat)])
    out["verify"]["deep"] = _best([bench_verify(url, len(records), True, trust)])
    return out


def bench_sqlite(
    records: list[Any], batches: tuple[int, ...], flush: float, repeat: int, trust: Any = None
) -> dict[str, Any]:
    from cloud_audit.store import SQLITE_SYNCHRONOUS

    with tempfile.TemporaryDirectory(prefix="bench-audit-") as tmp:
        made = iter(range(1_000_000))
        out = bench_engine(
            lambda: f"sqlite:///{Path(tmp) / f'audit-{next(made)}.sqlite'}", records, batches, flush, repeat, trust
        )
    out["settings"] = {"journal_mode": "WAL", "synchronous": SQLITE_SYNCHRONOUS}
    return out


def bench_postgres(
    base_url: str, records: list[Any], batches: tuple[int, ...], flush: float, repeat: int, trust: Any = None
) -> dict:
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
        out = bench_engine(new_url, records, batches, flush, repeat, trust)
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
    signed: Annotated[bool, typer.Option(help="sign the records and check the signatures on ingest and verify")] = True,
) -> None:
    """Ingest records/s on SQLite and PostgreSQL (durable batched commits) and chain verification records/s."""
    batches = tuple(batch or (500, 100))  # the first is the service's default (AUDIT_BATCH_SIZE): the summary's
    flush_interval_s = 0.2  # the service default: a batch is committed when full or 0.2 s old
    sample = _records(records)
    from cloud_audit.samples import sample_trust
    from cloud_audit.store import canonical_json

    trust = sample_trust("mec-bench") if signed else None

    result: dict[str, Any] = {
        "records": records,
        "record_bytes": round(sum(len(canonical_json(r)) for r in sample[:200]) / min(200, records)),
        "signed": signed,
        "sqlite": bench_sqlite(sample, batches, flush_interval_s, repeat, trust),
        "postgresql": bench_postgres(postgres_url, sample, batches, flush_interval_s, repeat, trust)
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
