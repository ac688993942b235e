"""Only authentic records reach the chain: the writer with a Verifier on a real SQLite store (no Zenoh)."""

from __future__ import annotations

import pytest
from cloud_audit.domain.trust import Offered, authenticate
from cloud_audit.samples import sample_records, sample_trust, sign_checkpoint, sign_records
from cloud_audit.store import AuditStore, canonical_json
from cloud_audit.writer import AuditWriter
from mindcavs_proto import SignedAuditRecord, seal
from mindcavs_proto.security import Role, record_digest


@pytest.fixture
def trust():
    return sample_trust("mec-1")


def write(store: AuditStore, trust, items, batch_size: int = 1000) -> AuditWriter:
    writer = AuditWriter(store, batch_size=batch_size, flush_interval_s=60.0, verifier=trust.verifier())
    writer.start()
    for item in items:
        writer.submit(item)
    assert writer.stop(timeout_s=10)
    return writer


def test_records_signed_by_their_mec_are_stored_with_their_envelopes(store, trust):
    records = sample_records("run-1", 20)
    writer = write(store, trust, sign_records(records, trust.mec))
    assert store.records("run-1") == records
    assert store.signed_seqs("mec-1") == list(range(20))
    assert store.quarantined() == []
    assert writer.stats.inserted == 20 and writer.stats.quarantined == 0


def test_an_unsigned_record_is_quarantined_and_never_chained(store, trust):
    records = sample_records("run-1", 3)
    writer = write(store, trust, [*sign_records(records[:2], trust.mec), records[2]])
    assert store.records("run-1") == records[:2]
    assert [(q.seq, q.reason) for q in store.quarantined()] == [(2, "unsigned")]
    assert writer.stats.quarantined == 1
    assert trust.verifier  # the reason is counted by the writer's verifier too
    assert writer.verifier.snapshot()["unsigned"] == 1


def test_forged_records_for_a_mec_and_for_a_made_up_mec_are_refused(store, trust):
    real = sample_records("run-1", 2)
    evil_mec = trust.signer_for("mec-evil", Role.MEC)  # a real MEC key, speaking for mec-1
    vehicle = trust.signer_for("V1", Role.VEHICLE)  # a vehicle's key, making up a chain
    key_pair = sample_trust("mec-1")  # a whole other deployment's mec-1
    forged_for_mec1 = sample_records("run-1", 1, start_seq=2, prev_hash=real[1].hash)[0]
    made_up = sample_records("run-1", 2, mec_id="mec-evil")
    verifier = trust.verifier()
    verifier.add(key_pair.mec.certificate)  # learnt, but not issued by this deployment's root
    writer = AuditWriter(store, batch_size=1000, flush_interval_s=60.0, verifier=verifier)
    writer.start()
    for item in [
        *sign_records(real, trust.mec),
        *sign_records([forged_for_mec1], evil_mec),
        *sign_records(made_up[:1], vehicle),
        *sign_records([forged_for_mec1], key_pair.mec),
    ]:
        writer.submit(item)
    writer.stop(timeout_s=10)
    assert store.records("run-1") == real
    reasons = sorted(q.reason for q in store.quarantined())
    assert reasons == ["bad_certificate", "not_permitted", "wrong_subject"]


def test_a_forgery_first_in_the_batch_does_not_replace_the_real_record(store, trust):
    """A forged copy of seq 1 (same record id, other content) ahead of the real one in one write batch."""
    real = sample_records("run-1", 2)
    forged = seal(real[1].model_copy(update={"rationale": "forged"}))
    rogue = sample_trust("mec-1").mec  # mec-1 of another deployment: unknown here
    items = [*sign_records(real[:1], trust.mec), *sign_records([forged], rogue), *sign_records(real[1:], trust.mec)]
    write(store, trust, items)
    assert store.records("run-1") == real
    assert [q.reason for q in store.quarantined()] == ["unknown_signer"]


def test_content_edited_under_a_valid_signature_is_refused(store, trust):
    record = sample_records("run-1", 1)[0]
    signed = sign_records([record], trust.mec)[0]
    edited = SignedAuditRecord(envelope=signed.envelope, record=record.model_copy(update={"rationale": "edited"}))
    write(store, trust, [edited])
    assert store.records("run-1") == []
    assert [q.reason for q in store.quarantined()] == ["bad_content"]


def test_one_bad_signature_in_a_linked_run_keeps_the_good_records(trust):
    """The batch check verifies a run's last signature; when it fails every record is checked on its own."""
    records = sample_records("run-1", 5)
    signed = sign_records(records, trust.mec)
    broken = signed[-1].envelope.model_copy(update={"signature": signed[0].envelope.signature})
    items = [Offered(s.record, canonical_json(s.record), s.envelope) for s in signed[:-1]]
    items.append(Offered(records[-1], canonical_json(records[-1]), broken))
    verifier = trust.verifier()
    accepted, refused = authenticate(items, verifier)
    assert [o.record.seq for o in accepted] == [0, 1, 2, 3]
    assert [(r.seq, r.reason) for r in refused] == [(4, "bad_signature")]
    assert verifier.snapshot()["accepted"] == 4


def test_a_linked_run_costs_one_signature_check(trust, monkeypatch):
    records = sample_records("run-1", 50)
    items = [Offered(s.record, canonical_json(s.record), s.envelope) for s in sign_records(records, trust.mec)]
    verifier = trust.verifier()
    checked = []
    real = verifier.signature_ok
    monkeypatch.setattr(verifier, "signature_ok", lambda *a: checked.append(a) or real(*a))
    accepted, refused = authenticate(items, verifier)
    assert len(accepted) == 50 and not refused
    assert len(checked) == 1 and checked[0][1] == record_digest(records[-1].hash)


def test_checkpoints_are_verified_and_a_forged_one_is_quarantined(store, trust):
    records = sample_records("run-1", 4)
    rogue = trust.signer_for("V1", Role.VEHICLE)
    good = sign_checkpoint(records[-1], trust.mec, final=True)
    forged = sign_checkpoint(records[1], rogue, final=True)
    writer = write(store, trust, [*sign_records(records, trust.mec), good, forged])
    assert writer.stats.checkpoints == 1
    assert store.checkpoint_count() == 1
    assert [(q.kind, q.reason) for q in store.quarantined()] == [("audit-checkpoint", "not_permitted")]


def test_without_a_verifier_records_are_stored_as_before(store):
    records = sample_records("run-1", 3)
    writer = AuditWriter(store, batch_size=1000, flush_interval_s=60.0)
    writer.start()
    for r in records:
        writer.submit(r)
    writer.stop(timeout_s=10)
    assert store.records("run-1") == records
