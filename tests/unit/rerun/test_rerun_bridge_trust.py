"""With a trust bundle the bridge shows only audit records their MEC signed, with content that hashes right."""

from __future__ import annotations

from cloud_audit.samples import sample_records, sample_trust, sign_records
from mindcavs_proto import SignedAuditRecord
from mindcavs_proto.security import OPEN, Identity, Role
from rerun_bridge.node import authentic_record


def test_a_record_signed_by_its_mec_is_shown() -> None:
    trust = sample_trust("mec-1")
    signed = sign_records(sample_records("run-1", 1), trust.mec)[0]
    assert authentic_record(Identity(None, trust.verifier()), signed) == signed.record


def test_forged_unsigned_and_edited_records_are_not_shown_and_are_counted() -> None:
    trust = sample_trust("mec-1")
    vehicle = trust.signer_for("V1", Role.VEHICLE)
    verifier = trust.verifier()
    identity = Identity(None, verifier)
    record = sample_records("run-1", 1)[0]
    genuine = sign_records([record], trust.mec)[0]
    by_a_vehicle = sign_records([record], vehicle)[0]
    edited = SignedAuditRecord(envelope=genuine.envelope, record=record.model_copy(update={"rationale": "forged"}))

    assert authentic_record(identity, record) is None  # no envelope
    assert authentic_record(identity, by_a_vehicle) is None
    assert authentic_record(identity, edited) is None  # the signed hash, other content
    counts = verifier.snapshot()
    assert (counts["unsigned"], counts["not_permitted"], counts["bad_content"]) == (1, 1, 1)


def test_without_a_trust_bundle_everything_is_shown_as_before() -> None:
    record = sample_records("run-1", 1)[0]
    assert authentic_record(OPEN, record) == record
