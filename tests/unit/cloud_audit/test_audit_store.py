"""Unit tests of the append-only audit store on SQLite."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import SQLITE_SYNCHRONOUS, AuditStore, StoreError
from mindcavs_proto import compute_hash


def test_append_then_read_back_round_trips_the_models(store: AuditStore) -> None:
    records = sample_records("run-1", 6)

    result = store.append_records(records)

    assert (result.inserted, result.duplicates, result.conflicts) == (6, 0, ())
    back = store.records("run-1")
    assert back == records
    assert all(compute_hash(r) == r.hash for r in back)  # the stored bytes still verify


def test_records_come_in_mec_then_seq_order_whatever_the_insert_order(store: AuditStore) -> None:
    mec1 = sample_records("run-1", 3, mec_id="mec-1")
    mec2 = sample_records("run-1", 3, mec_id="mec-2")
    store.append_records([mec2[2], mec1[1], mec2[0]])
    store.append_records([mec1[2], mec2[1], mec1[0]])

    assert [(r.mec_id, r.seq) for r in store.records("run-1")] == [(m, s) for m in ("mec-1", "mec-2") for s in range(3)]


def test_duplicate_mec_seq_is_skipped_and_the_original_kept(store: AuditStore) -> None:
    original = sample_records("run-1", 3)
    store.append_records(original)
    tampered = original[1].model_copy(update={"rationale": "rewritten later"})

    result = store.append_records([original[0], tampered, *sample_records("run-1", 1, start_seq=3)])

    assert (result.inserted, result.duplicates) == (1, 2)
    assert result.conflicts == (("mec-1", 1),)  # the exact re-send is no conflict, the rewrite is
    assert store.records("run-1")[1] == original[1]
    assert store.count_records() == 4


def test_duplicates_inside_one_batch_are_stored_once(store: AuditStore) -> None:
    record = sample_records("run-1", 1)[0]

    result = store.append_records([record, record])

    assert (result.inserted, result.duplicates, result.conflicts) == (1, 1, ())
    assert store.records("run-1") == [record]


def test_a_reused_record_id_is_a_duplicate_not_an_error(store: AuditStore) -> None:
    first, second = sample_records("run-1", 2)
    store.append_records([first])

    result = store.append_records([second.model_copy(update={"record_id": first.record_id})])

    assert (result.inserted, result.duplicates, result.conflicts) == (0, 1, (("mec-1", 1),))
    assert store.records("run-1") == [first]


def test_empty_batch_is_a_no_op(store: AuditStore) -> None:
    assert store.append_records([]).inserted == 0
    assert store.count_records() == 0


def test_upsert_run_inserts_once_and_never_overwrites(store: AuditStore) -> None:
    assert store.upsert_run(sample_manifest("run-1", seed=7)) is True
    assert store.upsert_run(sample_manifest("run-1", seed=99)) is False

    run = store.get_run("run-1")
    assert run is not None and run.manifest == sample_manifest("run-1", seed=7)
    assert (run.scenario, run.mode, run.seed, run.records) == ("S1", "mind", 7, 0)
    assert run.created is not None and run.created.utcoffset() is not None


def test_list_runs_counts_records_per_kind_including_runs_without_a_manifest(store: AuditStore) -> None:
    store.upsert_run(sample_manifest("run-a", scenario="S2", mode="ia"))
    store.upsert_run(sample_manifest("run-empty"))
    store.append_records(sample_records("run-a", 7))  # kinds cycle ACK, PLAN, NACK
    store.append_records(sample_records("run-orphan", 2, mec_id="mec-9"))

    runs = {r.run_id: r for r in store.list_runs()}

    assert list(runs) == ["run-a", "run-empty", "run-orphan"]
    assert runs["run-a"].counts == {"ACK": 3, "PLAN": 2, "NACK": 2} and runs["run-a"].records == 7
    assert (runs["run-a"].scenario, runs["run-a"].mode) == ("S2", "ia")
    assert runs["run-empty"].counts == {"ACK": 0, "PLAN": 0, "NACK": 0} and runs["run-empty"].records == 0
    assert runs["run-orphan"].scenario is None and runs["run-orphan"].records == 2


def test_get_run_knows_runs_from_records_alone_and_not_unknown_ones(store: AuditStore) -> None:
    store.append_records(sample_records("run-orphan", 3))

    orphan = store.get_run("run-orphan")

    assert orphan is not None and orphan.manifest is None and orphan.counts == {"ACK": 1, "PLAN": 1, "NACK": 1}
    assert store.get_run("never-seen") is None
    assert store.records("never-seen") == []


def test_data_survives_reopening_the_file(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'a.sqlite'}"
    records = sample_records("run-1", 4)
    with AuditStore(url) as first:
        first.append_records(records)
        first.upsert_run(sample_manifest("run-1"))
    with AuditStore(url) as again:
        assert again.records("run-1") == records
        assert [r.run_id for r in again.list_runs()] == ["run-1"]


def test_sqlite_runs_in_wal_mode_with_the_chosen_synchronous_level(tmp_path: Path, store: AuditStore) -> None:
    store.append_records(sample_records("run-1", 1))
    with store.engine.connect() as conn:
        raw = conn.connection.dbapi_connection
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        level = raw.execute("PRAGMA synchronous").fetchone()[0]
    assert level == {"NORMAL": 1, "FULL": 2}[SQLITE_SYNCHRONOUS]
    # WAL is a property of the file: a plain sqlite3 connection sees it too.
    with sqlite3.connect(tmp_path / "audit.sqlite") as plain:
        assert plain.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_in_memory_sqlite_is_shared_between_threads() -> None:
    with AuditStore("sqlite://") as store:
        thread = threading.Thread(target=store.append_records, args=(sample_records("run-1", 2),))
        thread.start()
        thread.join()
        assert store.count_records() == 2


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("sqlite:////nonexistent-dir/x/audit.sqlite", "unable to open database file"),
        ("mysql://user@localhost/db", "unsupported database 'mysql'"),
        ("postgresql+psycopg2://u:hunter2@127.0.0.1/db", "No module named 'psycopg2'"),
    ],
)
def test_a_bad_database_fails_with_one_line_and_no_password(url: str, expected: str) -> None:
    with pytest.raises(StoreError) as info:
        AuditStore(url)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message and "hunter2" not in message
