"""Signed records off the wire: what an arbiter sends is authenticated and stored byte for byte, without being
parsed in full or encoded again; anything of another shape takes the full decode, and nothing forged gets in."""

from __future__ import annotations

import json

import pytest
from cloud_audit.domain.wire import ReceivedRecord, decode_record_message, split_signed_record
from cloud_audit.samples import sample_records, sample_trust, sign_records
from cloud_audit.store import AuditStore, canonical_json
from cloud_audit.writer import AuditWriter
from mindcavs_proto import AuditRecord, SignedAuditRecord
from mindcavs_proto.audit import signed_record_bytes
from mindcavs_proto.codec import DecodeError, encode
from sqlalchemy import text


@pytest.fixture
def trust():
    return sample_trust("mec-1")


def arbiter_messages(trust, records: list[AuditRecord]) -> list[bytes]:
    """What the arbiter publishes: each record's stored form in its envelope (mindcavs_proto.signed_record_bytes)."""
    return [signed_record_bytes(s.envelope, canonical_json(r).encode("utf-8"))
            for s, r in zip(sign_records(records, trust.mec), records, strict=True)]


def ingest(store: AuditStore, trust, messages: list[bytes], verifier=True) -> AuditWriter:
    writer = AuditWriter(store, batch_size=1000, flush_interval_s=60.0,
                         verifier=trust.verifier() if verifier else None)
    writer.start()
    for raw in messages:
        writer.submit(decode_record_message(raw, unparsed_ok=writer.verifier is not None))
    assert writer.stop(timeout_s=10)
    return writer


def stored_bodies(store: AuditStore) -> list[str]:
    with store.engine.connect() as conn:
        return list(conn.execute(text("SELECT body FROM audit_records ORDER BY seq")).scalars())


def test_an_arbiters_message_is_split_without_parsing_the_record(trust) -> None:
    record = sample_records("run-1", 2)[1]
    raw = arbiter_messages(trust, [record])[0]
    received = split_signed_record(raw)
    assert isinstance(received, ReceivedRecord)
    assert received.body == canonical_json(record)
    assert (received.record.mec_id, received.record.seq, received.record.hash) == (record.mec_id, 1, record.hash)
    assert received.envelope == SignedAuditRecord.model_validate_json(raw).envelope


def test_records_from_the_wire_are_stored_as_received_and_read_back_equal(store, trust) -> None:
    records = sample_records("run-1", 12)
    messages = arbiter_messages(trust, records)
    writer = ingest(store, trust, messages)
    assert (writer.stats.inserted, writer.stats.quarantined) == (12, 0)
    assert stored_bodies(store) == [canonical_json(r) for r in records]
    assert store.records("run-1") == records
    assert store.verify_run("run-1", deep=True, roots=[trust.root.certificate]).ok


def test_a_body_edited_under_a_valid_envelope_is_quarantined_not_stored(store, trust) -> None:
    records = sample_records("run-1", 3)
    messages = arbiter_messages(trust, records)
    messages[1] = messages[1].replace(b" for V", b" by V")  # the signed hash no longer covers the content
    writer = ingest(store, trust, messages)
    assert [r.seq for r in store.records("run-1")] == [0, 2]
    assert [(q.seq, q.reason) for q in store.quarantined()] == [(1, "bad_content")]
    assert writer.stats.quarantined == 1


def test_a_second_record_member_cannot_smuggle_other_columns_in(store, trust) -> None:
    genuine, other = sample_records("run-1", 2)
    raw = arbiter_messages(trust, [genuine])[0]
    forged_body = canonical_json(other.model_copy(update={"seq": 0, "hash": genuine.hash}))
    # The same signed record, followed by a second "record" member a lenient parser might take instead.
    smuggled = raw[:-1] + b',"record":' + forged_body.encode() + b"}"
    assert split_signed_record(smuggled) is None  # not the arbiter's shape: left to the full decode
    ingest(store, trust, [smuggled])  # which reads the last member, re-encodes it, and finds it not signed
    assert store.records("run-1") == []
    assert [(q.seq, q.reason) for q in store.quarantined()] == [(0, "bad_content")]


def test_a_record_encoded_another_way_takes_the_full_decode_and_is_stored_canonically(store, trust) -> None:
    records = sample_records("run-1", 3)
    messages = [encode(s) for s in sign_records(records, trust.mec)]  # pydantic's field order, not sorted keys
    assert all(split_signed_record(m) is None for m in messages)
    assert all(isinstance(decode_record_message(m, unparsed_ok=True), SignedAuditRecord) for m in messages)
    ingest(store, trust, messages)
    assert stored_bodies(store) == [canonical_json(r) for r in records]


def test_without_a_trust_bundle_records_are_parsed_in_full(store, trust) -> None:
    records = sample_records("run-1", 2)
    messages = arbiter_messages(trust, records)
    assert all(isinstance(decode_record_message(m, unparsed_ok=False), SignedAuditRecord) for m in messages)
    writer = AuditWriter(store, batch_size=10, flush_interval_s=60.0)
    writer.start()
    assert not writer.submit(split_signed_record(messages[0]))  # an unparsed body is never taken on trust
    assert writer.stop(timeout_s=10)
    assert writer.stats.dropped == 1 and store.records("run-1") == []


@pytest.mark.parametrize(
    "raw",
    [b"", b"{}", b'{"envelope":{}}', b'{"envelope":{"signer":"x"},"record":{}}', b'{"envelope":', b"\xff\xfe"],
)
def test_malformed_messages_are_refused_with_a_decode_error(raw: bytes) -> None:
    assert split_signed_record(raw) is None
    with pytest.raises(DecodeError):
        decode_record_message(raw, unparsed_ok=True)


def test_json_of_the_message_is_unchanged_by_splitting(trust) -> None:
    raw = arbiter_messages(trust, sample_records("run-1", 1))[0]
    received = split_signed_record(raw)
    assert received is not None
    assert json.loads(raw)["record"] == json.loads(received.body)


def test_a_genuine_body_with_its_hash_member_moved_is_stored_as_sent_and_deep_verification_says_not_canonical(
    store, trust
) -> None:
    record = sample_records("run-1", 1)[0]
    body = canonical_json(record)
    member = f',"hash":"{record.hash}"'
    moved = body.replace(member, "", 1)[:-1] + member + "}"  # same members, hash last
    assert json.loads(moved) == json.loads(body) and moved != body
    envelope = sign_records([record], trust.mec)[0].envelope
    ingest(store, trust, [signed_record_bytes(envelope, moved.encode())])
    assert store.records("run-1") == [record]
    assert store.verify_run("run-1").ok  # same content, right hash
    deep = store.verify_run("run-1", deep=True)
    assert [(p.seq, p.kind) for p in deep.problems] == [(0, "not_canonical")]
