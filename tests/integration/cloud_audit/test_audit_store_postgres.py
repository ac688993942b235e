"""The audit store's behaviour on the real PostgreSQL: the unit tests' contract, on the other dialect."""

from __future__ import annotations

import threading

import pytest
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import AuditStore
from cloud_audit.writer import AuditWriter
from mindcavs_proto import compute_hash

pytestmark = pytest.mark.postgres


def test_dialect_is_postgresql_and_tables_live_in_the_test_schema(pg_store: AuditStore, postgres_url: str) -> None:
    assert pg_store.dialect == "postgresql"
    schema = postgres_url.rsplit("%3D", 1)[1]
    with pg_store.engine.connect() as conn:
        tables = set(
            conn.exec_driver_sql(
                "SELECT table_name FROM information_schema.tables WHERE table_schema = %s", (schema,)
            ).scalars()
        )
    assert {"audit_records", "runs"} <= tables


def test_append_then_read_back_round_trips_the_models(pg_store: AuditStore) -> None:
    records = sample_records("run-1", 6)

    result = pg_store.append_records(records)

    assert (result.inserted, result.duplicates, result.conflicts) == (6, 0, ())
    back = pg_store.records("run-1")
    assert back == records
    assert all(compute_hash(r) == r.hash for r in back)


def test_records_come_in_mec_then_seq_order(pg_store: AuditStore) -> None:
    mec1 = sample_records("run-1", 3, mec_id="mec-1")
    mec2 = sample_records("run-1", 3, mec_id="mec-2")
    pg_store.append_records([mec2[2], mec1[1], mec2[0], mec1[2], mec2[1], mec1[0]])

    assert [(r.mec_id, r.seq) for r in pg_store.records("run-1")] == [
        (m, s) for m in ("mec-1", "mec-2") for s in range(3)
    ]


def test_duplicate_mec_seq_is_skipped_and_the_original_kept(pg_store: AuditStore) -> None:
    original = sample_records("run-1", 3)
    pg_store.append_records(original)
    tampered = original[1].model_copy(update={"rationale": "rewritten later"})

    result = pg_store.append_records([original[0], tampered, *sample_records("run-1", 1, start_seq=3)])

    assert (result.inserted, result.duplicates, result.conflicts) == (1, 2, (("mec-1", 1),))
    assert pg_store.records("run-1")[1] == original[1]
    assert pg_store.count_records() == 4


def test_duplicates_inside_one_batch_and_reused_record_ids_never_raise(pg_store: AuditStore) -> None:
    first, second = sample_records("run-1", 2)

    assert pg_store.append_records([first, first]).inserted == 1
    result = pg_store.append_records([second.model_copy(update={"record_id": first.record_id})])

    assert (result.inserted, result.duplicates) == (0, 1)
    assert pg_store.records("run-1") == [first]


def test_concurrent_writers_of_the_same_records_store_each_once(pg_store: AuditStore, postgres_url: str) -> None:
    records = sample_records("run-1", 300)
    results = []
    # Two stores = two connection pools, as two cloud-audit replicas on one database would be.
    with AuditStore(postgres_url) as other:
        threads = [
            threading.Thread(target=lambda s=s: results.append(s.append_records(records))) for s in (pg_store, other)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    assert len(results) == 2 and sum(r.inserted for r in results) == 300
    assert sum(r.duplicates for r in results) == 300
    assert pg_store.records("run-1") == records


def test_runs_manifests_and_counts(pg_store: AuditStore) -> None:
    assert pg_store.upsert_run(sample_manifest("run-a", scenario="S2", mode="ia", seed=3)) is True
    assert pg_store.upsert_run(sample_manifest("run-a", seed=99)) is False
    pg_store.append_records(sample_records("run-a", 7))
    pg_store.append_records(sample_records("run-orphan", 2, mec_id="mec-9"))

    runs = {r.run_id: r for r in pg_store.list_runs()}
    detail = pg_store.get_run("run-a")

    assert list(runs) == ["run-a", "run-orphan"]
    assert runs["run-a"].counts == {"ACK": 3, "PLAN": 2, "NACK": 2} and runs["run-a"].seed == 3
    assert runs["run-orphan"].scenario is None and runs["run-orphan"].records == 2
    assert detail is not None and detail.manifest == sample_manifest("run-a", scenario="S2", mode="ia", seed=3)
    assert detail.created is not None and detail.created.utcoffset() is not None
    assert pg_store.get_run("never-seen") is None


def test_the_batching_writer_on_postgresql(pg_store: AuditStore) -> None:
    records = sample_records("run-1", 500)
    writer = AuditWriter(pg_store, batch_size=100, flush_interval_s=60.0)
    writer.start()
    writer.submit(sample_manifest("run-1"))
    for r in records:
        writer.submit(r)
    writer.stop()

    assert pg_store.records("run-1") == records
    # Batches count items: the manifest takes one place in the first of 6 transactions of at most 100.
    assert (writer.stats.inserted, writer.stats.batches, writer.stats.runs) == (500, 6, 1)
