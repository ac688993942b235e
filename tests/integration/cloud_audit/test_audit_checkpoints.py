"""/verify against the MECs' signed checkpoints, on SQLite and PostgreSQL: someone with the database but not the
MEC's key can neither cut the chain's tail nor rewrite it with recomputed hashes unnoticed."""

from __future__ import annotations

import anyio
import httpx
import pytest
from cloud_audit.api import create_app
from cloud_audit.samples import sample_records, sample_result, sample_trust, sign_checkpoint, sign_records
from cloud_audit.store import AuditStore, canonical_json
from cloud_audit.writer import AuditWriter
from mindcavs_proto import seal

from .test_audit_append_only import execute, triggers_off

RUN = "run-1"
N = 30


@pytest.fixture
def trust():
    return sample_trust("mec-1")


def signed_run(store: AuditStore, trust, final: bool = True) -> list:
    """A run of N signed records with a checkpoint at seq 9 and (if `final`) the final one at N - 1."""
    records = sample_records(RUN, N)
    writer = AuditWriter(store, batch_size=7, flush_interval_s=60.0, verifier=trust.verifier())
    writer.start()
    for item in [*sign_records(records, trust.mec), sign_checkpoint(records[9], trust.mec),
                 *([sign_checkpoint(records[-1], trust.mec, final=True)] if final else [])]:
        writer.submit(item)
    assert writer.stop(timeout_s=30)
    store.add_result(sample_result(RUN))
    return records


def kinds(report) -> set[str]:
    return {p.kind for p in report.problems}


def delete_tail(store: AuditStore, first_seq: int) -> None:
    with triggers_off(store):
        execute(store, "DELETE FROM audit_records WHERE seq >= :s", s=first_seq)


def test_a_signed_run_verifies_and_is_authenticated(any_store, trust):
    signed_run(any_store, trust)
    report = any_store.verify_run(RUN, roots=[trust.root.certificate])
    assert report.ok, report.problems
    assert report.authenticated == {"mec-1": True}
    assert [(c.seq, c.final, c.signature, c.reached) for c in report.checkpoints] == [
        (9, False, "valid", True), (N - 1, True, "valid", True)
    ]


@pytest.mark.parametrize("k", [1, 5])
def test_deleting_the_last_k_records_is_detected(any_store, trust, k):
    signed_run(any_store, trust)
    delete_tail(any_store, N - k)
    report = any_store.verify_run(RUN, roots=[trust.root.certificate])
    assert not report.ok
    assert "truncated" in kinds(report)
    assert report.authenticated == {"mec-1": False}


def test_deleting_the_tail_and_its_final_checkpoint_is_detected_too(any_store, trust):
    signed_run(any_store, trust)
    delete_tail(any_store, 12)
    with triggers_off(any_store, "audit_checkpoints"):
        execute(any_store, "DELETE FROM audit_checkpoints WHERE seq > 9")
    report = any_store.verify_run(RUN, roots=[trust.root.certificate])
    assert not report.ok and "no_final_checkpoint" in kinds(report)


def test_a_rewrite_with_every_hash_recomputed_is_detected(any_store, trust):
    records = signed_run(any_store, trust)
    rewritten, prev = [], records[9].hash
    for r in records[10:]:
        changed = r.model_copy(update={"prev_hash": prev, "hash": ""})
        if r.seq == 10:
            changed = changed.model_copy(update={"rationale": "it was V1's fault"})
        changed = seal(changed)
        rewritten.append(changed)
        prev = changed.hash
    delete_tail(any_store, 10)
    with triggers_off(any_store):
        for r in rewritten:
            execute(any_store, "INSERT INTO audit_records (body, stored_unix_s) VALUES (:b, 0)", b=canonical_json(r))
    report = any_store.verify_run(RUN, roots=[trust.root.certificate])
    assert {p.kind for p in report.problems} == {"checkpoint_mismatch"}  # hashes and links all look right
    assert report.authenticated == {"mec-1": False}


def test_a_checkpoint_signed_under_another_root_does_not_count(any_store, trust):
    signed_run(any_store, trust)
    report = any_store.verify_run(RUN, roots=[sample_trust().root.certificate])
    assert "bad_checkpoint" in kinds(report) and report.authenticated == {"mec-1": False}


def test_a_database_from_before_signatures_stays_readable_and_says_it_is_unsigned(any_store, trust):
    records = sample_records(RUN, 5)
    any_store.append_records(records)  # what the store held before signatures existed
    assert any_store.records(RUN) == records

    async def call() -> httpx.Response:
        app = create_app(any_store, trusted_roots=[trust.root.certificate])
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://audit.test") as c:
            return await c.get(f"/runs/{RUN}/verify")

    body = anyio.run(call).json()
    assert body["ok"] is True and body["authenticated"] is False
    assert body["checkpoints"] == [] and body["chains"][0]["authenticated"] is False


def test_the_verify_route_reports_checkpoints_and_authentication(any_store, trust):
    signed_run(any_store, trust)
    delete_tail(any_store, N - 2)

    async def call() -> httpx.Response:
        app = create_app(any_store, trusted_roots=[trust.root.certificate])
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://audit.test") as c:
            return await c.get(f"/runs/{RUN}/verify")

    body = anyio.run(call).json()
    assert body["ok"] is False and body["authenticated"] is False
    assert "truncated" in {p["problem"] for p in body["problems"]}
    assert [c["reached"] for c in body["checkpoints"]] == [True, False]


def test_a_final_checkpoint_of_a_head_checkpointed_before_is_kept(any_store, trust):
    """The periodic checkpoint and the run's final one may name the same head: both are stored."""
    records = sample_records(RUN, 3)
    writer = AuditWriter(any_store, batch_size=100, flush_interval_s=60.0, verifier=trust.verifier())
    writer.start()
    for item in [*sign_records(records, trust.mec), sign_checkpoint(records[-1], trust.mec)]:
        writer.submit(item)
    writer.stop(timeout_s=30)
    writer = AuditWriter(any_store, batch_size=100, flush_interval_s=60.0, verifier=trust.verifier())
    writer.start()
    writer.submit(sign_checkpoint(records[-1], trust.mec, final=True))
    writer.stop(timeout_s=30)
    any_store.add_result(sample_result(RUN))
    report = any_store.verify_run(RUN, roots=[trust.root.certificate])
    assert report.ok, report.problems
    assert [c.final for c in report.checkpoints] == [False, True]
