"""The security core: certificates chained to a root, envelopes, and the Verifier's checks in 1609.2 order."""

from __future__ import annotations

import base64

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from mindcavs_proto import AuditAck
from mindcavs_proto.security import (
    DEFAULT_ALGORITHM,
    LOCKSTEP_FUTURE_S,
    LOCKSTEP_PAST_S,
    PERMISSION_EMERGENCY,
    REPLAY_WINDOW,
    Algorithm,
    Certificate,
    Reason,
    Role,
    SecurityError,
    Signer,
    TrustRoot,
    Verifier,
    generate_key,
    load_private_key,
    message_digest,
    save_private_key,
)

NOW = 1_800_000_000.0
DIGEST = b"\x01" * 32


class Clock:
    def __init__(self, t: float = NOW) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture(params=list(Algorithm))
def root(request) -> TrustRoot:
    """A root of each algorithm: new key sets are P-256, earlier ones Ed25519, and both must verify."""
    return TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10, algorithm=request.param)


def member(root: TrustRoot, subject: str, role: Role, clock: Clock, **kw) -> Signer:
    key = generate_key(root.certificate.algorithm)
    cert = root.issue(subject, role, key.public_key(), lifetime_s=3600, now_unix_s=NOW - 10, **kw)
    return Signer(key, cert, clock=clock)


def verifier(root: TrustRoot, clock: Clock, *signers: Signer) -> Verifier:
    return Verifier(root.certificate, [s.certificate for s in signers], clock=clock)


def test_a_mec_signed_record_verifies_and_counts_as_accepted(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, mec)
    verdict = v.verify("audit-record", DIGEST, mec.sign("audit-record", DIGEST), subject="mec-1")
    assert verdict.ok and verdict.certificate.subject == "mec-1"
    assert v.snapshot() == {"accepted": 1}


def test_unknown_signer_and_a_certificate_of_another_root_are_refused(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    other_root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10)
    rogue = member(other_root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, mec)
    forged = rogue.sign("audit-record", DIGEST)
    assert v.verify("audit-record", DIGEST, forged, "mec-1").reason is Reason.UNKNOWN_SIGNER
    v.add(rogue.certificate)  # learning it does not make it trusted: the root did not sign it
    again = rogue.sign("audit-record", DIGEST)
    assert v.verify("audit-record", DIGEST, again, "mec-1").reason is Reason.BAD_CERTIFICATE


def test_a_certificate_edited_after_issue_no_longer_chains(root, clock):
    vehicle = member(root, "V1", Role.VEHICLE, clock)
    promoted = vehicle.certificate.model_copy(update={"role": Role.MEC})
    forger = Signer(vehicle.private_key, promoted, clock=clock)
    v = verifier(root, clock)
    v.add(promoted)
    assert v.verify("decision", DIGEST, forger.sign("decision", DIGEST)).reason is Reason.BAD_CERTIFICATE


@pytest.mark.parametrize(
    ("role", "subject", "kind", "claimed", "reason"),
    [
        (Role.VEHICLE, "V1", "decision", None, Reason.NOT_PERMITTED),
        (Role.VEHICLE, "V1", "audit-record", "mec-1", Reason.NOT_PERMITTED),
        (Role.VEHICLE, "V1", "tick", None, Reason.NOT_PERMITTED),
        (Role.VEHICLE, "V1", "audit-ack", None, Reason.NOT_PERMITTED),
        (Role.VEHICLE, "V1", "control", "V2", Reason.WRONG_SUBJECT),
        (Role.MEC, "mec-1", "audit-record", "mec-2", Reason.WRONG_SUBJECT),
        (Role.MEC, "mec-1", "tick", None, Reason.NOT_PERMITTED),
        (Role.CONDUCTOR, "sim-conductor", "decision", None, Reason.NOT_PERMITTED),
        (Role.RERUN_BRIDGE, "rerun-bridge", "audit-ack", None, Reason.NOT_PERMITTED),
        (Role.MEC, "mec-1", "no-such-kind", None, Reason.NOT_PERMITTED),
    ],
)
def test_a_role_may_say_only_its_own_kinds_for_its_own_id(root, clock, role, subject, kind, claimed, reason):
    signer = member(root, subject, role, clock)
    v = verifier(root, clock, signer)
    assert v.verify(kind, DIGEST, signer.sign(kind, DIGEST), claimed).reason is reason
    assert v.snapshot()[reason.value] == 1


@pytest.mark.parametrize(
    ("role", "subject", "kind", "claimed"),
    [
        (Role.VEHICLE, "V1", "control", "V1"),
        (Role.VEHICLE, "V1", "intent", "V1"),
        (Role.CONDUCTOR, "sim-conductor", "tick", None),
        (Role.CLOUD_AUDIT, "cloud-audit", "audit-ack", None),
        (Role.MEC, "mec-1", "decision", None),
        (Role.MEC, "mec-1", "audit-checkpoint", "mec-1"),
    ],
)
def test_each_role_may_say_what_it_owns(root, clock, role, subject, kind, claimed):
    signer = member(root, subject, role, clock)
    assert verifier(root, clock, signer).verify(kind, DIGEST, signer.sign(kind, DIGEST), claimed).ok


def test_stale_and_future_messages_are_refused_but_audit_records_are_not_timed(root, clock):
    cloud = member(root, "cloud-audit", Role.CLOUD_AUDIT, clock)
    mec = member(root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, cloud, mec)
    old_ack, old_record = cloud.sign("audit-ack", DIGEST), mec.sign("audit-record", DIGEST)
    clock.t += 120  # two minutes later, the spool resends the record; the old ack is stale
    assert v.verify("audit-ack", DIGEST, old_ack).reason is Reason.STALE
    assert v.verify("audit-record", DIGEST, old_record, "mec-1").ok
    assert v.verify("audit-ack", DIGEST, cloud.sign("audit-ack", DIGEST)).ok  # a new one is fresh
    conductor = member(root, "sim-conductor", Role.CONDUCTOR, clock)
    v.add(conductor.certificate)
    ahead = Clock(clock.t + LOCKSTEP_FUTURE_S + 0.5)
    early = Signer(conductor.private_key, conductor.certificate, clock=ahead).sign("tick", DIGEST)
    assert v.verify("tick", DIGEST, early).reason is Reason.FUTURE
    # lockstep messages are verified on arrival: a starved thread's few seconds are fine, a past run's tick is not
    slow, replayed = conductor.sign("tick", DIGEST), conductor.sign("tick", DIGEST)
    clock.t += 5.0
    assert v.verify("tick", DIGEST, slow).ok
    clock.t += LOCKSTEP_PAST_S
    assert v.verify("tick", DIGEST, replayed).reason is Reason.STALE


def test_a_replayed_message_is_refused_and_out_of_order_inside_the_window_is_not(root, clock):
    conductor = member(root, "sim-conductor", Role.CONDUCTOR, clock)
    v = verifier(root, clock, conductor)
    first, second = conductor.sign("tick", DIGEST), conductor.sign("tick", DIGEST)
    assert v.verify("tick", DIGEST, second).ok
    assert v.verify("tick", DIGEST, first).ok  # delivered late but inside the window
    assert v.verify("tick", DIGEST, first).reason is Reason.REPLAY
    assert v.verify("tick", DIGEST, second).reason is Reason.REPLAY


def test_a_sequence_that_fell_out_of_the_window_is_a_replay(root, clock):
    conductor = member(root, "sim-conductor", Role.CONDUCTOR, clock)
    v = verifier(root, clock, conductor)
    old = conductor.sign("tick", DIGEST)
    conductor._seq += REPLAY_WINDOW + 1
    assert v.verify("tick", DIGEST, conductor.sign("tick", DIGEST)).ok
    assert v.verify("tick", DIGEST, old).reason is Reason.REPLAY


def test_a_bad_signature_does_not_advance_the_replay_window(root, clock):
    conductor = member(root, "sim-conductor", Role.CONDUCTOR, clock)
    v = verifier(root, clock, conductor)
    envelope = conductor.sign("tick", DIGEST)
    assert v.verify("tick", b"\x02" * 32, envelope).reason is Reason.BAD_SIGNATURE  # another message's digest
    assert v.verify("tick", DIGEST, envelope).ok


def test_a_signature_for_one_kind_does_not_verify_as_another(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, mec)
    envelope = mec.sign("decision", DIGEST)
    assert v.verify("audit-record", DIGEST, envelope, "mec-1").reason is Reason.BAD_SIGNATURE


def test_an_expired_certificate_is_refused(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, mec)
    clock.t += 7200  # the certificate lived an hour
    assert v.verify("decision", DIGEST, mec.sign("decision", DIGEST)).reason is Reason.EXPIRED_CERTIFICATE


def test_unsigned_is_a_reason_too(root, clock):
    v = verifier(root, clock)
    assert v.verify("tick", DIGEST, None).reason is Reason.UNSIGNED


def test_failures_are_logged_once_per_signer_and_reason_but_all_counted(root, clock, caplog):
    vehicle = member(root, "V1", Role.VEHICLE, clock)
    v = verifier(root, clock, vehicle)
    for _ in range(5):
        v.verify("tick", DIGEST, vehicle.sign("tick", DIGEST))
    assert v.snapshot()["not_permitted"] == 5
    assert sum("refused tick signed by 'V1'" in r.getMessage() for r in caplog.records) == 1


def test_permissions_travel_in_the_certificate(root, clock):
    ambulance = member(root, "V9", Role.VEHICLE, clock, permissions=[PERMISSION_EMERGENCY])
    car = member(root, "V1", Role.VEHICLE, clock)
    assert PERMISSION_EMERGENCY in ambulance.certificate.permissions
    assert PERMISSION_EMERGENCY not in car.certificate.permissions


def test_a_signer_refuses_a_key_that_is_not_its_certificates(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    with pytest.raises(SecurityError):
        Signer(Ed25519PrivateKey.generate(), mec.certificate)


def test_the_message_digest_is_that_of_its_canonical_json():
    ack = AuditAck(mec_id="mec-1", stored_through_seq=4, highest_seq=4, records=5, wall_time_unix_s=NOW + 0.1)
    same = AuditAck.model_validate_json(ack.model_dump_json())
    assert message_digest(ack) == message_digest(same)
    assert message_digest(ack) != message_digest(ack.model_copy(update={"stored_through_seq": 3}))


def test_a_private_key_file_is_owner_only_and_reads_back(tmp_path):
    key = Ed25519PrivateKey.generate()
    path = tmp_path / "k" / "mec-1.key.pem"
    save_private_key(path, key)
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_private_key(path).public_key().public_bytes_raw() == key.public_key().public_bytes_raw()
    (tmp_path / "bad.pem").write_text("nope")
    with pytest.raises(SecurityError, match="bad.pem"):
        load_private_key(tmp_path / "bad.pem")


def test_evidence_signed_while_the_certificate_was_valid_stays_valid_after_it_expired(root, clock):
    mec = member(root, "mec-1", Role.MEC, clock)
    v = verifier(root, clock, mec)
    record = mec.sign("audit-record", DIGEST)
    clock.t += 7200
    assert v.verify("audit-record", DIGEST, record, "mec-1").ok
    assert v.verify("audit-record", DIGEST, mec.sign("audit-record", DIGEST), "mec-1").reason is (
        Reason.EXPIRED_CERTIFICATE
    )


def test_a_deployment_gives_every_participant_a_working_identity(tmp_path):
    from mindcavs_proto.security import Participant, identity_files, issue_deployment, load_identity

    bundle = issue_deployment(tmp_path, [Participant("V1", Role.VEHICLE), Participant("mec-1", Role.MEC)])
    assert {c.subject for c in bundle.certificates} == {"V1", "mec-1"}
    files = identity_files(tmp_path, "mec-1")
    me = load_identity(str(files.key_file), str(files.cert_file), str(files.trust_bundle))
    envelope = me.signer.sign("decision", DIGEST)
    assert me.verifier.verify("decision", DIGEST, envelope).ok
    with pytest.raises(SecurityError, match="go together"):
        load_identity(str(files.key_file), "", "")
    other = tmp_path / "other"
    issue_deployment(other, [Participant("mec-1", Role.MEC)])
    with pytest.raises(SecurityError, match="not issued by the root"):
        load_identity(str(files.key_file), str(files.cert_file), str(other / "trust.json"))


def test_trusted_roots_must_be_root_certificates(tmp_path):
    from mindcavs_proto.security import Participant, identity_files, issue_deployment, load_identity

    issue_deployment(tmp_path, [Participant("mec-1", Role.MEC)])
    files = identity_files(tmp_path, "mec-1")
    ok = load_identity("", "", str(files.trust_bundle), str(tmp_path / "root.cert.json"))
    assert [r.subject for r in ok.trusted_roots] == ["root", "root"]
    with pytest.raises(SecurityError, match="not a root certificate"):
        load_identity("", "", "", str(files.cert_file))


def test_new_keys_are_p256_with_64_byte_deterministic_signatures(clock):
    root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10)
    assert root.certificate.algorithm is DEFAULT_ALGORITHM is Algorithm.P256
    mec = member(root, "mec-1", Role.MEC, clock)
    a, b = mec.private_key, mec.certificate
    first = Signer(a, b, clock=clock).sign("decision", DIGEST)
    assert len(base64.b64decode(first.signature)) == 64
    again = Signer(a, b, clock=clock).sign("decision", DIGEST)  # same clock, same seq: RFC 6979 gives the same bytes
    assert again.signature == first.signature
    assert '"algorithm":"ecdsa-p256"' in b.model_dump_json()


def test_an_ed25519_certificate_of_an_earlier_key_set_keeps_its_bytes_and_verifies(clock):
    root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10, algorithm=Algorithm.ED25519)
    mec = member(root, "mec-1", Role.MEC, clock)
    stored = mec.certificate.model_dump_json()
    assert "algorithm" not in stored  # as certificates were written before P-256
    legacy = Certificate.model_validate_json(stored)
    assert legacy.digest == mec.certificate.digest and legacy.algorithm is Algorithm.ED25519
    v = Verifier(Certificate.model_validate_json(root.certificate.model_dump_json()), [legacy], clock=clock)
    assert v.verify("audit-record", DIGEST, mec.sign("audit-record", DIGEST), "mec-1").ok


@pytest.mark.parametrize("signature", [b"", b"\x00" * 63, b"\x00" * 64, b"\xff" * 64, b"\x01" * 65])
def test_malformed_p256_signatures_are_refused_not_raised(clock, signature):
    root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10)
    mec = member(root, "mec-1", Role.MEC, clock)
    envelope = mec.sign("decision", DIGEST).model_copy(update={"signature": base64.b64encode(signature).decode()})
    assert verifier(root, clock, mec).verify("decision", DIGEST, envelope).reason is Reason.BAD_SIGNATURE


def test_a_p256_key_does_not_sign_for_an_ed25519_certificate(clock):
    root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10)
    ed = generate_key(Algorithm.ED25519)
    cert = root.issue("mec-1", Role.MEC, ed.public_key(), lifetime_s=3600, now_unix_s=NOW - 10)
    with pytest.raises(SecurityError):
        Signer(generate_key(Algorithm.P256), cert)


def test_a_paired_envelope_signs_a_decision_and_its_record_at_once(clock):
    from mindcavs_proto.security import PAIR_KIND, Envelope

    root = TrustRoot.generate(lifetime_s=86_400, now_unix_s=NOW - 10)
    mec = member(root, "mec-1", Role.MEC, clock)
    v = Verifier(root.certificate, [mec.certificate], clock=clock)
    decision, record = b"\x02" * 32, b"\x03" * 32
    envelope = mec.sign_pair(decision, record)
    assert envelope.pair == (decision.hex(), record.hex())
    assert v.verify("decision", decision, envelope).ok  # what the vehicle checks: its reply's digest
    assert v.verify("audit-record", record, envelope, "mec-1").ok  # what cloud-audit checks: the record's hash
    # each receiver checks its own half: a decision is not a record, another record or decision is not this one
    assert not v.signature_ok("decision", record, envelope)
    assert not v.signature_ok("audit-record", decision, envelope)
    assert not v.signature_ok("audit-record", b"\x04" * 32, envelope)
    assert not v.signature_ok("status", decision, envelope)  # a pair serves these two kinds only
    for forged in ((decision.hex(), (b"\x04" * 32).hex()), (record.hex(), decision.hex()), ("zz", record.hex())):
        assert not v.signature_ok("decision", decision, envelope.model_copy(update={"pair": forged}))
    # the signature is over the pair as its own kind: it is no signature of either half alone
    unpaired = envelope.model_copy(update={"pair": None})
    assert not v.signature_ok("decision", decision, unpaired) and not v.signature_ok(PAIR_KIND, decision, unpaired)
    stored = Envelope.model_validate_json(envelope.model_dump_json(), strict=True)
    assert stored == envelope and v.signature_ok("audit-record", record, stored)
    assert "pair" not in mec.sign("decision", decision).model_dump_json()  # other envelopes keep their bytes
