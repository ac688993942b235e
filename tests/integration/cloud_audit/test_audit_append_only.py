"""Immutability enforced by the database itself (SQLite, PostgreSQL); tampering behind its back is found by verify."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import anyio
import httpx
import pytest
from cloud_audit.api import create_app
from cloud_audit.samples import (
    sample_frames,
    sample_manifest,
    sample_records,
    sample_result,
    sample_trust,
    sign_checkpoint,
    sign_records,
)
from cloud_audit.schema import APPEND_ONLY_TABLES, physical_table
from cloud_audit.store import AuditStore, canonical_json
from cloud_audit.writer import AuditWriter
from mindcavs_proto import seal
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError


def filled(store: AuditStore) -> list:
    records = sample_records("run-1", 8)
    store.upsert_run(sample_manifest("run-1"))
    store.add_result(sample_result("run-1"))
    store.add_frames("run-1", sample_frames("run-1", 3))
    store.append_records(records)
    store.append_records([records[2].model_copy(update={"rationale": "conflicting copy"})])  # one chain issue
    # A signed chain of another MEC with its checkpoint, and an unsigned record (quarantined): rows in every
    # table of the signatures revision.
    trust = sample_trust("mec-2")
    signed = sample_records("run-signed", 3, mec_id="mec-2")
    writer = AuditWriter(store, batch_size=100, flush_interval_s=60.0, verifier=trust.verifier())
    writer.start()
    for item in [*sign_records(signed, trust.mec), sign_checkpoint(signed[-1], trust.mec, final=True),
                 *sample_records("run-signed", 1, mec_id="mec-3")]:
        writer.submit(item)
    writer.stop(timeout_s=30)
    return records


def execute(store: AuditStore, sql: str, **params: object) -> None:
    with store.engine.begin() as conn:
        conn.execute(text(sql), params)


def refusal(store: AuditStore, sql: str, **params: object) -> str:
    """The database's error message for `sql`; fails the test if the statement goes through."""
    with pytest.raises(DBAPIError) as info:
        execute(store, sql, **params)
    return str(info.value.orig)


@contextmanager
def triggers_off(store: AuditStore, table: str = "audit_records") -> Iterator[None]:
    """What an attacker with DDL rights does: take the triggers away, change rows, put the triggers back."""
    if store.dialect == "postgresql":
        physical = physical_table(store.dialect, table)
        execute(store, f"ALTER TABLE {physical} DISABLE TRIGGER USER")
        try:
            yield
        finally:
            execute(store, f"ALTER TABLE {physical} ENABLE TRIGGER USER")
        return
    with store.engine.connect() as conn:
        triggers = conn.execute(
            text("SELECT name, sql FROM sqlite_master WHERE type = 'trigger' AND tbl_name = :t"), {"t": table}
        ).all()
    for name, _ in triggers:
        execute(store, f"DROP TRIGGER {name}")
    try:
        yield
    finally:
        for _, sql in triggers:
            execute(store, sql)


def verify(store: AuditStore, run_id: str = "run-1") -> dict:
    async def call() -> httpx.Response:
        transport = httpx.ASGITransport(app=create_app(store))
        async with httpx.AsyncClient(transport=transport, base_url="http://audit.test") as client:
            return await client.get(f"/runs/{run_id}/verify")

    response = anyio.run(call)
    assert response.status_code == 200, response.text
    return response.json()


@pytest.mark.parametrize("table", APPEND_ONLY_TABLES)
@pytest.mark.parametrize("statement", ["UPDATE {table} SET id = id", "DELETE FROM {table}"])
def test_update_and_delete_are_refused_by_the_database(any_store: AuditStore, table: str, statement: str) -> None:
    if table == "runs":
        statement = statement.replace("id = id", "seed = seed + 1")
    if table == "certificates":
        statement = statement.replace("id = id", "subject = subject")
    filled(any_store)
    with any_store.engine.connect() as conn:
        before = conn.execute(text(f"SELECT count(*) FROM {table}")).scalar_one()
    assert before > 0

    message = refusal(any_store, statement.format(table=table))

    assert f"{table} is append-only" in message
    with any_store.engine.connect() as conn:
        assert conn.execute(text(f"SELECT count(*) FROM {table}")).scalar_one() == before


def test_a_targeted_update_of_one_record_is_refused(any_store: AuditStore) -> None:
    records = filled(any_store)
    body = canonical_json(records[3]).replace(" for V", " by V")
    message = refusal(any_store, "UPDATE audit_records SET body = :body WHERE seq = 3", body=body)
    assert "append-only: UPDATE refused" in message
    assert any_store.records("run-1")[3] == records[3]


@pytest.mark.postgres
def test_truncate_and_upserts_are_refused_on_postgresql(pg_store: AuditStore) -> None:
    filled(pg_store)
    for table in APPEND_ONLY_TABLES:
        message = refusal(pg_store, f"TRUNCATE {physical_table('postgresql', table)}")
        assert f"{table} is append-only: TRUNCATE refused" in message
    upsert = (
        "INSERT INTO runs (run_id, scenario, mode, seed, manifest, created_unix_s) "
        "VALUES ('run-1', 'S1', 'mind', 9, '{}', 0) ON CONFLICT (run_id) DO UPDATE SET seed = excluded.seed"
    )
    assert "append-only" in refusal(pg_store, upsert)
    assert pg_store.get_run("run-1").seed == 0


def test_insert_or_replace_cannot_overwrite_a_record_on_sqlite(tmp_path) -> None:
    with AuditStore(f"sqlite:///{tmp_path / 'a.sqlite'}") as store:
        records = filled(store)
        other = canonical_json(records[1].model_copy(update={"rationale": "replaced"}))
        execute(store, "INSERT OR REPLACE INTO audit_records (body, stored_unix_s) VALUES (:b, 0)", b=other)
        execute(store, "INSERT OR REPLACE INTO audit_records (id, body, stored_unix_s) VALUES (1, :b, 0)", b=other)
        execute(store, "INSERT OR REPLACE INTO runs VALUES ('run-1', 'S9', 'ia', 9, '{}', 0)")
        assert store.records("run-1") == records
        assert store.get_run("run-1").scenario == "S1"


def test_generated_columns_cannot_be_changed_even_without_triggers(any_store: AuditStore) -> None:
    filled(any_store)
    with triggers_off(any_store):
        message = refusal(any_store, "UPDATE audit_records SET kind = 'ACK' WHERE seq = 2")
    # SQLite: a generated column; PostgreSQL: a column of the view computed from the body.
    assert "generated column" in message or "not updatable" in message
    assert any_store.records("run-1")[2].kind == "NACK"


def test_a_record_edited_behind_the_triggers_back_is_reported_by_verify_with_its_seq(any_store: AuditStore) -> None:
    records = filled(any_store)
    assert verify(any_store)["ok"] is True
    edited = canonical_json(records[5]).replace(" for V", " by V")
    with triggers_off(any_store):
        execute(any_store, "UPDATE audit_records SET body = :body WHERE mec_id = 'mec-1' AND seq = 5", body=edited)
    assert "append-only" in refusal(any_store, "DELETE FROM audit_records WHERE seq = 5")  # triggers are back

    body = verify(any_store)

    assert (body["ok"], body["records"], body["first_bad_seq"]) == (False, 8, 5)
    assert [(p["seq"], p["problem"]) for p in body["problems"]] == [(5, "bad_hash")]


def test_a_resealed_record_and_a_deleted_one_are_reported_too(any_store: AuditStore) -> None:
    records = filled(any_store)
    resealed = canonical_json(seal(records[2].model_copy(update={"rationale": "rewritten, resealed"})))
    with triggers_off(any_store):
        execute(any_store, "UPDATE audit_records SET body = :body WHERE mec_id = 'mec-1' AND seq = 2", body=resealed)
        execute(any_store, "DELETE FROM audit_records WHERE mec_id = 'mec-1' AND seq = 6")

    body = verify(any_store)

    assert body["first_bad_seq"] == 2
    assert [(p["seq"], p["problem"]) for p in body["problems"]] == [(2, "link_broken"), (6, "missing")]
    assert body["missing"] == [{"mec_id": "mec-1", "first": 6, "last": 6}]


def test_migrating_again_is_a_no_op(database_url: str) -> None:
    with AuditStore(database_url) as first:
        first.append_records(sample_records("run-1", 3))
        revision = first.revision
    with AuditStore(database_url) as again:
        assert again.revision == revision and again.count_records() == 3 and again.verify_run("run-1").ok


@pytest.mark.postgres
def test_replicas_migrating_at_once_on_postgresql_migrate_once(postgres_url: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AUDIT_")} | {"AUDIT_DATABASE_URL": postgres_url}
    procs = [
        subprocess.Popen([sys.executable, "-m", "cloud_audit", "migrate"], env=env, stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    outcomes = [(p.wait(timeout=120), p.stderr.read() if p.stderr else "") for p in procs]
    for p in procs:
        if p.stderr:
            p.stderr.close()
    assert [code for code, _ in outcomes] == [0, 0, 0], outcomes
    with AuditStore(postgres_url, migrate_schema=False) as store:
        store.append_records(sample_records("run-1", 3))
        assert store.verify_run("run-1").ok


def test_threads_of_one_process_opening_stores_at_once_migrate_once(database_url: str) -> None:
    errors: list[BaseException] = []

    def open_store() -> None:
        try:
            with AuditStore(database_url) as store:
                store.count_records()
        except BaseException as exc:  # collected, so the assertion names it
            errors.append(exc)

    threads = [threading.Thread(target=open_store) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_a_long_run_verified_by_worker_processes_finds_what_one_process_finds(database_url: str, monkeypatch) -> None:
    """Verification shared out to processes (slices of seqs) reports the same problems at the same seqs."""
    from cloud_audit import store as store_module

    monkeypatch.setattr(store_module, "VERIFY_PARALLEL_MIN_RECORDS", 10)  # this run is short; the code is the same
    with AuditStore(database_url, verify_workers=2) as parallel, AuditStore(database_url, verify_workers=0) as single:
        records = sample_records("run-0", 5) + sample_records("run-1", 40, start_seq=5)
        records = _rechained(records)
        parallel.append_records(records)
        assert parallel.verify_run("run-1").ok and parallel.verify_workers_running  # the workers did verify
        edited = canonical_json(records[17]).replace(" for V", " by V")
        resealed = canonical_json(seal(records[31].model_copy(update={"rationale": "rewritten, resealed"})))
        unreadable = canonical_json(records[4]).replace(f'"kind":"{records[4].kind}"', '"kind":"BOGUS"')
        with triggers_off(parallel):
            execute(parallel, "UPDATE audit_records SET body = :b WHERE mec_id = 'mec-1' AND seq = 17", b=edited)
            execute(parallel, "UPDATE audit_records SET body = :b WHERE mec_id = 'mec-1' AND seq = 31", b=resealed)
            execute(parallel, "UPDATE audit_records SET body = :b WHERE mec_id = 'mec-1' AND seq = 4", b=unreadable)

        shared, alone = parallel.verify_run("run-1"), single.verify_run("run-1")

    def found(report) -> list[tuple[int, str, str]]:
        return [(p.seq, p.kind, p.detail) for p in report.problems]

    assert [(seq, kind) for seq, kind, _ in found(shared)] == [(4, "unreadable"), (17, "bad_hash"), (31, "link_broken")]
    assert found(shared) == found(alone)
    assert (shared.records, shared.missing, shared.chains) == (alone.records, alone.missing, alone.chains)


def _rechained(records: list) -> list:
    """Records of several sample runs sealed into one chain (each run's sample starts its own)."""
    chained, prev = [], records[0].prev_hash
    for r in records:
        sealed = seal(r.model_copy(update={"prev_hash": prev}))
        chained.append(sealed)
        prev = sealed.hash
    return chained
