"""Unit tests of the store on SQLite beyond append: ingest issues, paging, telemetry, results, export, migrations."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from cloud_audit import migrate
from cloud_audit.samples import sample_frames, sample_manifest, sample_records, sample_result
from cloud_audit.store import AuditStore, StoreError
from mindcavs_proto import AuditRecord, compute_hash, seal


def test_the_store_is_migrated_to_the_head_revision(store: AuditStore) -> None:
    assert store.revision == migrate.head_revision() == migrate.current_revision(store.engine)


def test_an_unmigrated_database_is_refused_without_auto_migration(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'a.sqlite'}"
    with pytest.raises(StoreError, match="cloud-audit migrate"):
        AuditStore(url, migrate_schema=False)
    with AuditStore(url) as migrated:
        assert migrated.revision == migrate.head_revision()
    with AuditStore(url, migrate_schema=False) as again:  # now it is at the head
        assert again.revision == migrate.head_revision()


def test_a_pre_migration_store_is_adopted_with_its_records_and_runs(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite"
    records = sample_records("run-1", 5)
    manifest = sample_manifest("run-1", seed=3)
    with sqlite3.connect(db) as old:  # the schema cloud-audit created before it had migrations
        old.executescript(
            """
            CREATE TABLE audit_records (record_id VARCHAR(128) PRIMARY KEY, mec_id VARCHAR(128) NOT NULL,
                seq BIGINT NOT NULL, run_id VARCHAR(128) NOT NULL, vehicle_id VARCHAR(128) NOT NULL,
                kind VARCHAR(8) NOT NULL, step INTEGER NOT NULL, sim_time_s FLOAT NOT NULL,
                wall_time_unix_s FLOAT NOT NULL, prev_hash VARCHAR(64) NOT NULL, hash VARCHAR(64) NOT NULL,
                body TEXT NOT NULL, CONSTRAINT uq_audit_records_mec_seq UNIQUE (mec_id, seq));
            CREATE INDEX ix_audit_records_run ON audit_records (run_id, mec_id, seq);
            CREATE INDEX ix_audit_records_run_kind ON audit_records (run_id, kind);
            CREATE TABLE runs (run_id VARCHAR(128) PRIMARY KEY, scenario VARCHAR(256) NOT NULL,
                mode VARCHAR(16) NOT NULL, seed BIGINT NOT NULL, manifest TEXT NOT NULL, created DATETIME NOT NULL);
            """
        )
        from cloud_audit.store import canonical_json

        old.executemany(
            "INSERT INTO audit_records VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            [
                (
                    r.record_id,
                    r.mec_id,
                    r.seq,
                    r.run_id,
                    r.vehicle_id,
                    r.kind,
                    r.step,
                    r.sim_time_s,
                    r.wall_time_unix_s,
                    r.prev_hash,
                    r.hash,
                    canonical_json(r),
                )
                for r in records
            ],
        )
        old.execute(
            "INSERT INTO runs VALUES (?,?,?,?,?,?)",
            ("run-1", "S1", "mind", 3, canonical_json(manifest), "2026-01-02 03:04:05.000000"),
        )

    with AuditStore(f"sqlite:///{db}") as store:
        assert store.records("run-1") == records
        run = store.get_run("run-1")
        assert run is not None and run.manifest == manifest and run.created is not None
        assert run.created.year == 2026
        assert store.verify_run("run-1").ok
    with sqlite3.connect(db) as plain:
        tables = {name for (name,) in plain.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert not any(t.startswith("legacy_") for t in tables)


def test_ingest_detects_bad_hashes_broken_links_and_bad_genesis(store: AuditStore) -> None:
    records = sample_records("run-1", 6)
    forged = records[2].model_copy(update={"rationale": "changed after sealing"})  # hash no longer matches
    resealed = seal(records[4].model_copy(update={"prev_hash": "f" * 64}))  # its own hash fine, link broken
    bad_start = seal(sample_records("run-1", 1, mec_id="mec-2")[0].model_copy(update={"prev_hash": "a" * 64}))

    result = store.append_records([records[0], records[1], forged, records[3], resealed, bad_start])

    kinds = {(i.mec_id, i.seq, i.kind) for i in result.issues}
    assert kinds == {("mec-1", 2, "bad_hash"), ("mec-1", 3, "link_broken"), ("mec-2", 0, "bad_genesis")}
    assert result.inserted == 6  # evidence is stored anyway, and flagged
    assert store.issue_counts() == {"bad_hash": 1, "link_broken": 1, "bad_genesis": 1}

    # The successor arriving later sees the broken link from the other side too.
    late = store.append_records([records[5]])
    assert {(i.seq, i.kind) for i in late.issues} == {(4, "link_broken")}
    assert [i.seq for i in store.issues("mec-1")] == [2, 3, 4]


def test_a_resent_record_is_no_issue_and_a_conflicting_one_is_recorded_once(store: AuditStore) -> None:
    records = sample_records("run-1", 3)
    store.append_records(records)
    other = records[1].model_copy(update={"rationale": "another story"})

    assert store.append_records(records).issues == ()
    first = store.append_records([other])
    again = store.append_records([other])

    assert first.conflicts == again.conflicts == (("mec-1", 1),)
    assert [(i.kind, i.found) for i in store.issues()] == [("conflict", other.hash)]
    assert first.stored == (("mec-1", 1),)  # the key is stored (with the first content)


def test_seq_islands_are_the_stored_ranges_per_mec(store: AuditStore) -> None:
    chain = sample_records("run-1", 10)
    store.append_records([r for r in chain if r.seq not in (3, 4, 8)])
    store.append_records(sample_records("run-1", 2, mec_id="mec-2"))

    assert store.seq_islands() == [("mec-1", 0, 2), ("mec-1", 5, 7), ("mec-1", 9, 9), ("mec-2", 0, 1)]


def test_record_pages_filter_by_vehicle_kind_and_time_and_count_the_total(store: AuditStore) -> None:
    records = sample_records("run-1", 12)  # steps 1..12 -> 0.1..1.2 s; V1/V2 alternate; ACK, PLAN, NACK cycle
    store.append_records(records)
    store.append_records(sample_records("run-2", 3, mec_id="mec-2"))

    total, page = store.record_page("run-1", limit=5, offset=10)
    assert total == 12 and [r.seq for r in page] == [10, 11]
    total, page = store.record_page("run-1", vehicle_id="V2", kind="PLAN")
    assert [r.seq for r in page] == [1, 7] and total == 2
    total, page = store.record_page("run-1", from_s=0.3, to_s=0.5)
    assert [r.seq for r in page] == [2, 3, 4]
    assert store.record_page("run-1", vehicle_id="nobody") == (0, [])


def test_get_record_by_id(store: AuditStore) -> None:
    records = sample_records("run-1", 3)
    store.append_records(records)
    assert store.get_record(records[1].record_id) == records[1]
    assert store.get_record("nope") is None


def test_telemetry_frames_are_kept_once_per_step_and_paged_by_time(store: AuditStore) -> None:
    frames = sample_frames("run-1", 50)
    assert store.add_frames("run-1", frames) == 50
    assert store.add_frames("run-1", [frames[3].model_copy(update={"sim_time_s": 99.0})]) == 0  # first one stays

    total, page = store.telemetry_page("run-1", from_s=1.0, to_s=1.5)
    assert total == 6 and [f.step for f in page] == [10, 11, 12, 13, 14, 15]
    assert store.frame_at("run-1", 1.25) == frames[12]
    assert store.frame_at("run-1", 1.2) == frames[12]  # 12 * 0.1 is "at" 1.2 s
    assert store.frame_at("run-2", 1.0) is None
    assert store.telemetry_page("run-1")[1] == frames


def test_runs_are_known_from_telemetry_or_results_alone(store: AuditStore) -> None:
    store.add_frames("run-t", sample_frames("run-t", 2))
    assert store.add_result(sample_result("run-r")) is True
    assert store.add_result(sample_result("run-r")) is False

    assert [r.run_id for r in store.list_runs()] == ["run-r", "run-t"]
    detail = store.get_run("run-r")
    assert detail is not None and detail.metrics == sample_result("run-r") and detail.manifest is None
    assert store.run_known("run-t") and not store.run_known("run-x")


def test_the_latest_result_of_a_run_is_its_metrics(store: AuditStore) -> None:
    store.add_result(sample_result("run-1"))
    newer = sample_result("run-1").model_copy(update={"gap_violations": 2})
    store.add_result(newer)
    run = store.get_run("run-1")
    assert run is not None and run.metrics == newer


def test_vehicle_known_from_records_manifest_or_telemetry(store: AuditStore) -> None:
    store.append_records(sample_records("run-1", 1, vehicle_ids=("V7",)))
    store.upsert_run(sample_manifest("run-1"))  # S1 has V1 and V2
    store.add_frames("run-2", sample_frames("run-2", 1, vehicle_ids=("V5",)))

    assert store.vehicle_known("run-1", "V7") and store.vehicle_known("run-1", "V2")
    assert store.vehicle_known("run-2", "V5")
    assert not store.vehicle_known("run-1", "V5") and not store.vehicle_known("run-2", "V1")


def test_export_is_a_header_then_manifest_result_records_verbatim_and_frames(store: AuditStore) -> None:
    records = sample_records("run-1", 4)
    store.upsert_run(sample_manifest("run-1"))
    store.add_result(sample_result("run-1"))
    store.append_records(records)
    store.add_frames("run-1", sample_frames("run-1", 3))

    lines = [json.loads(line) for line in store.export_lines("run-1")]

    assert [line["type"] for line in lines] == ["header", "manifest", "result", *["record"] * 4, *["telemetry"] * 3]
    assert lines[0]["run_id"] == "run-1" and lines[0]["records"] == 4 and lines[0]["telemetry_frames"] == 3
    exported = [AuditRecord.model_validate(line["record"]) for line in lines if line["type"] == "record"]
    assert exported == records and all(compute_hash(r) == r.hash for r in exported)
