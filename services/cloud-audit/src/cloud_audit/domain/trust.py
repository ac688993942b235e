"""Which offered audit records are authentic: signed by their own MEC, content matching the signed hash (pure).

Checking one Ed25519 signature costs ~60-100 µs, more than storing the record. The chain makes most of them
unnecessary: a record's hash covers its prev_hash, which is its predecessor's hash, which covers the
predecessor's content. So in a run of consecutive, linked records of one MEC whose bodies hash to their
hashes, a valid signature on the last one authenticates every one of them. Each run's last signature is
checked; only when it fails is every record of the run checked on its own (to keep the good ones).
Every record's envelope is still checked for signer, certificate, role and subject (cheap lookups).
"""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import AuditRecord
from mindcavs_proto.security import Envelope, Reason, Verifier, record_digest

from .verify import body_hash_ok
from .wire import RecordHead

KIND = "audit-record"


@dataclass(frozen=True)
class Offered:
    """A record as it came: its canonical body (hash included) and its envelope (None: unsigned)."""

    record: AuditRecord | RecordHead  # a head only when the body came unparsed off the wire (domain.wire)
    body: str
    envelope: Envelope | None
    hashed: bool = False  # the body is known to hash to the record's hash (checked when it was received)


@dataclass(frozen=True)
class Refused:
    """A record (or checkpoint) refused: why, and what it claimed; kept in quarantine, never in a chain."""

    kind: str
    mec_id: str | None
    seq: int | None
    signer: str | None
    reason: str
    detail: str
    body: str


def refuse(offered: Offered, reason: Reason, detail: str = "") -> Refused:
    signer = offered.envelope.signer if offered.envelope is not None else None
    return Refused(KIND, offered.record.mec_id, offered.record.seq, signer, reason.value, detail, offered.body)


def authenticate(items: list[Offered], verifier: Verifier) -> tuple[list[Offered], list[Refused]]:
    """Split a write batch into authentic records (in their given order) and refused ones."""
    refused: list[Refused] = []
    candidates: list[Offered] = []
    for item in items:
        if item.envelope is None:
            refused.append(refuse(item, verifier.fail(Reason.UNSIGNED, "?", KIND).reason or Reason.UNSIGNED))
            continue
        verdict = verifier.authorise(KIND, item.envelope, subject=item.record.mec_id)
        if not verdict:
            refused.append(refuse(item, verdict.reason or Reason.NOT_PERMITTED, verdict.detail))
        elif not item.hashed and not body_hash_ok(item.body, item.record.hash):
            detail = "the content does not hash to the signed hash"
            verifier.fail(Reason.BAD_CONTENT, item.envelope.signer, KIND, detail)
            refused.append(refuse(item, Reason.BAD_CONTENT, detail))
        else:
            candidates.append(item)
    good: set[int] = set()  # ids of the accepted Offered objects
    for run in _linked_runs(candidates):
        last = run[-1]
        assert last.envelope is not None
        if verifier.signature_ok(KIND, record_digest(last.record.hash), last.envelope):
            good.update(id(item) for item in run)
            continue
        for item in run:
            assert item.envelope is not None
            if verifier.signature_ok(KIND, record_digest(item.record.hash), item.envelope):
                good.add(id(item))
            else:
                verifier.fail(Reason.BAD_SIGNATURE, item.envelope.signer, KIND)
                refused.append(refuse(item, Reason.BAD_SIGNATURE))
    verifier.count_accepted(len(good))
    return [item for item in candidates if id(item) in good], refused


def _linked_runs(items: list[Offered]) -> list[list[Offered]]:
    """Maximal runs of consecutive seqs of one MEC, each linked to the one before; a key offered twice stands
    alone (which of two copies is genuine is for its own signature to say)."""
    by_key: dict[tuple[str, int], list[Offered]] = {}
    for item in items:
        by_key.setdefault((item.record.mec_id, item.record.seq), []).append(item)
    runs: list[list[Offered]] = []
    current: list[Offered] = []
    for key in sorted(by_key):
        copies = by_key[key]
        if len(copies) > 1:
            runs.extend([c] for c in copies)
            if current:
                runs.append(current)
            current = []
            continue
        item = copies[0]
        if current and not _follows(current[-1].record, item.record):
            runs.append(current)
            current = []
        current.append(item)
    if current:
        runs.append(current)
    return runs


def _follows(before: AuditRecord | RecordHead, after: AuditRecord | RecordHead) -> bool:
    return after.mec_id == before.mec_id and after.seq == before.seq + 1 and after.prev_hash == before.hash
