"""A MEC's signed audit record as it came off the wire: its envelope, its exact body bytes and the few fields
the chain needs, without parsing or re-encoding the whole record (pure).

An arbiter publishes `{"envelope":E,"record":BODY}`, where BODY is the record's stored form (canonical JSON,
hash included; `mindcavs_proto.signed_record_bytes`). Parsing the whole record (~70-160 µs here) and
encoding it again for the `body` column (~130 µs) cost most of ingest. Neither is needed for a signed record:
once BODY hashes to its `hash` member and the MEC's signature over that hash verifies (domain.trust), BODY
is, byte for byte, what that MEC sealed, so it is stored as received. Every field the store and the trust
checks use is read from BODY itself (`RecordHead`), never from elsewhere in the message, so the columns the
database derives from the body and the fields the checks used cannot disagree.

The body's bytes are kept, so a sender could move the top-level `hash` member elsewhere in an otherwise
genuine body and it would still hash right: the same content in another order. It is stored as sent (a
copy of a stored record in another order is refused as a conflict, as any differing copy is), `deep`
verification reports such a body as `not_canonical`, and only a MEC may put records on the router.

Whatever does not have this shape is left to the full decode (`None`): nothing is refused here. That
includes a body that does not hash to its own `hash` member: a sender may encode the record its own way
(pydantic's field order, say); the full decode stores the record's canonical form, and the trust checks
then judge that.
"""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import AuditRecord, SignedAuditRecord
from mindcavs_proto.codec import DecodeError, decode
from mindcavs_proto.security import Envelope
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .verify import body_hash_ok

_OPEN = b'{"envelope":'
_MIDDLE = b'},"record":'  # an envelope is a flat object of ids, digests, integers and base64: no '}' inside


class RecordHead(BaseModel):
    """The fields of an audit record that storing and authenticating it use (the rest of its body is kept
    as bytes). Strict, like every wire type; other members are ignored here, not allowed through: the
    body is what its MEC signed, and `deep` verification parses it in full."""

    model_config = ConfigDict(frozen=True, extra="ignore", strict=True)

    record_id: str
    mec_id: str
    seq: int = Field(ge=0)
    run_id: str
    prev_hash: str
    hash: str


@dataclass(frozen=True)
class ReceivedRecord:
    """A signed record split off the wire: the fields the chain needs, the body as received (known to hash to
    its hash), the envelope."""

    record: RecordHead
    body: str
    envelope: Envelope


def split_signed_record(raw: bytes) -> ReceivedRecord | None:
    """The parts of a `{"envelope":…,"record":…}` message, or None when it is not of that exact shape."""
    if not (raw.startswith(_OPEN) and raw.endswith(b"}")):
        return None
    middle = raw.find(_MIDDLE, len(_OPEN))
    if middle < 0:
        return None
    body = raw[middle + len(_MIDDLE) : -1]
    try:
        envelope = Envelope.model_validate_json(raw[len(_OPEN) : middle + 1], strict=True)
        head = RecordHead.model_validate_json(body)
        text = body.decode("utf-8")
    except (ValidationError, UnicodeDecodeError):
        return None
    if not body_hash_ok(body, head.hash):
        return None
    return ReceivedRecord(head, text, envelope)


def decode_record_message(raw: bytes, unparsed_ok: bool) -> ReceivedRecord | SignedAuditRecord | AuditRecord:
    """What came on `audit/<mec_id>`: a signed record (split, when `unparsed_ok`: its signature will be checked
    before it is stored; else parsed in full) or, from before signatures, a bare record. DecodeError if neither."""
    if unparsed_ok:
        received = split_signed_record(raw)
        if received is not None:
            return received
    signed_first = b'"envelope"' in raw[:32]
    first, second = (SignedAuditRecord, AuditRecord) if signed_first else (AuditRecord, SignedAuditRecord)
    try:
        return decode(first, raw)
    except DecodeError as exc:
        try:
            return decode(second, raw)
        except DecodeError:
            raise exc from None
