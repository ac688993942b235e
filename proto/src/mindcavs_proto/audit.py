"""Audit record R = <I, P, P-hat, o, d> with ids, sequence number, times and its hash chain."""

from __future__ import annotations

import hashlib
import json

from pydantic import Field, model_validator

from .base import SCHEMA_VERSION, WireModel
from .intent import DecisionKind, Intent, Plan, ValidatorVerdict
from .kinematics import BSM, Observation
from .scenario import RoadSpec
from .security import Envelope

GENESIS_HASH = "0" * 64


class ActivePlan(WireModel):
    """An approved plan in the arbiter's database D, with the state it started from."""

    vehicle_id: str
    request_id: str
    plan: Plan
    start_step: int
    start_sim_time_s: float
    start_x_m: float
    start_lane: int
    start_speed_mps: float


class ReplayContext(WireModel):
    """What re-deciding a recorded request needs beyond I, P, o and D: the arbiter's inputs at decision time."""

    request_step: int
    request_sim_time_s: float
    decided_step: int
    bsms: tuple[BSM, ...] = Field(description="Latest states of the vehicles relevant to the decision")
    road: RoadSpec
    dt_s: float
    mode: str
    seed: int
    limits: dict[str, float | int]
    latency: dict[str, float]
    jitter_s: float
    reasoner: str
    raw_output: str | None = Field(default=None, description="An LLM reasoner's verbatim answer, replayed as is")
    batch_index: int = 0
    batch_size: int = 1
    # Joint revision (omitted when off, so earlier records keep their hashes): the policy's settings, and the
    # relevant vehicles that could not be asked to yield at this decision (emergency, over budget, in the batch).
    joint: dict[str, float | int] | None = Field(default=None, exclude_if=lambda value: value is None)
    not_yielding: tuple[str, ...] = Field(default=(), exclude_if=lambda value: not value)


class DirectiveCause(WireModel):
    """Links a yielder's audit record (joint revision) to the request whose decision asked it to yield."""

    request_id: str
    vehicle_id: str


class AuditRecord(WireModel):
    """One arbitration outcome, immutable once written; `hash` covers every other field."""

    schema_version: int = SCHEMA_VERSION
    record_id: str
    mec_id: str
    seq: int = Field(ge=0, description="Per-MEC sequence number, gap-free")
    run_id: str
    request_id: str
    vehicle_id: str
    kind: DecisionKind
    step: int
    sim_time_s: float
    effective_step: int
    wall_time_unix_s: float
    arbitration_latency_ms: float
    reasoner: str
    config_version: str
    intent: Intent
    plan: Plan
    approved_plan: Plan | None
    observation: Observation
    rationale: str
    verdict: ValidatorVerdict
    context: tuple[ActivePlan, ...] = Field(default=(), description="Active plans the decision was taken against")
    replay: ReplayContext | None = Field(default=None, description="Inputs needed to re-decide exactly (replay)")
    # Set on a yielder's record only (request_id is then the directive id; intent, plan and observation are
    # the causing request's, which re-deciding needs); omitted otherwise, so other records keep their hashes.
    caused_by: DirectiveCause | None = Field(default=None, exclude_if=lambda value: value is None)
    prev_hash: str
    hash: str = ""


def _canonical_json(data: object) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def canonical_bytes(record: AuditRecord, fragments: CanonicalFragments | None = None) -> bytes:
    """Canonical encoding hashed into the chain: sorted-key compact JSON of all fields but `hash`.

    With `fragments`, the context plans and replay BSMs are taken from that cache: the same bytes (JSON
    encoding is compositional: a member's text does not depend on where it sits), built faster when many
    records share those objects, as the records of one batch do.
    """
    if fragments is None:
        return _canonical_json(record.model_dump(mode="json", exclude={"hash"})).encode("utf-8")
    segments, texts = _segments(record, fragments)
    return _join(segments, texts).encode("utf-8")


def _segments(record: AuditRecord, fragments: CanonicalFragments) -> tuple[list[str | None], dict[str | None, str]]:
    """The record's canonical members in key order: runs of plain members, and the keys encoded apart.

    Returns the segment list (a key, or None for the next run of plain members) and the texts: each
    encoded key's value, and under None the runs in order (a list joined by `_join`). The `hash` member
    has its place in the order but no text yet: canonical bytes leave it out, the stored body fills it.
    """
    replay = record.replay
    if replay is None:
        replay_text = "null"
    else:
        bsms = "[" + ",".join(fragments.of(b) for b in replay.bsms) + "]"
        inner_segments, inner_texts = _split(replay.model_dump(mode="json", exclude={"bsms"}), ["bsms"])
        inner_texts["bsms"] = bsms
        replay_text = _join(inner_segments, inner_texts)
    segments, texts = _split(record.model_dump(mode="json", exclude={"hash", "context", "replay"}), _APART)
    texts["context"] = "[" + ",".join(fragments.of(p) for p in record.context) + "]"
    texts["replay"] = replay_text
    return segments, texts


_APART = ["context", "hash", "replay"]  # the record's members encoded apart from the plain ones (sorted)


def _split(plain: dict[str, object], apart: list[str]) -> tuple[list[str | None], dict]:
    """Segments of `{**plain, **apart members}` in sorted key order; plain runs encoded a run at a time."""
    segments: list[str | None] = []
    runs: list[str] = []
    lower: str | None = None
    for upper in [*apart, None]:
        run = {k: v for k, v in plain.items() if (lower is None or k > lower) and (upper is None or k < upper)}
        if run:
            segments.append(None)
            runs.append(_canonical_json(run)[1:-1])
        if upper is not None:
            segments.append(upper)
        lower = upper
    return segments, {None: runs}


def _join(segments: list[str | None], texts: dict) -> str:
    """A JSON object from `_split`'s segments: plain runs as encoded, apart members whose text is given."""
    runs = iter(texts[None])
    parts = [next(runs) if key is None else f'"{key}":{texts[key]}' for key in segments if key is None or key in texts]
    return "{" + ",".join(parts) + "}"


class CanonicalFragments:
    """Canonical JSON of immutable sub-models (active plans, BSMs), kept by identity while they are reused.

    Every record of a batch lists the nearby vehicles' plans and BSMs; those are the same frozen objects
    from record to record, so each is encoded once instead of once per record. An entry holds its object,
    so its id cannot be reused while the entry exists; the cache is emptied when it reaches `max_items`.
    """

    def __init__(self, max_items: int = 8192) -> None:
        self.max_items = max_items
        self._by_id: dict[int, tuple[object, str]] = {}

    def of(self, model: WireModel) -> str:
        """The canonical JSON text of `model`."""
        hit = self._by_id.get(id(model))
        if hit is not None:  # the entry keeps its object alive, so this id is still that object
            return hit[1]
        text = _canonical_json(model.model_dump(mode="json"))
        if len(self._by_id) >= self.max_items:
            self._by_id.clear()
        self._by_id[id(model)] = (model, text)
        return text


def compute_hash(record: AuditRecord) -> str:
    """SHA-256 of the record's canonical encoding (which includes `prev_hash`)."""
    return hashlib.sha256(canonical_bytes(record)).hexdigest()


def seal(record: AuditRecord) -> AuditRecord:
    """Return the record with its `hash` filled in (the arbiter uses `seal_encoded`, which is faster)."""
    return record.model_copy(update={"hash": compute_hash(record)})


def seal_encoded(record: AuditRecord, fragments: CanonicalFragments) -> tuple[AuditRecord, bytes]:
    """The sealed record and its stored form: sorted-key compact JSON of every field, `hash` included.

    The body is the canonical bytes with the `"hash"` member in its sorted place, made from the same
    segments (no second encoding of the whole record): what cloud-audit stores and verifies.
    """
    segments, texts = _segments(record, fragments)
    digest = hashlib.sha256(_join(segments, texts).encode("utf-8")).hexdigest()
    texts["hash"] = f'"{digest}"'
    return record.model_copy(update={"hash": digest}), _join(segments, texts).encode("utf-8")


class SeqRange(WireModel):
    """An inclusive range of per-MEC sequence numbers."""

    first: int = Field(ge=0)
    last: int = Field(ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> SeqRange:
        if self.last < self.first:
            raise ValueError("last must be >= first")
        return self


class AuditAck(WireModel):
    """What the cloud has durably stored of one MEC's audit chain (published after commits and periodically).

    Every seq <= `highest_seq` that is not inside one of `missing` is stored (committed), so the arbiter may drop
    it from its spool. `missing` covers [0, highest_seq]; `stored_through_seq` is the end of the gap-free prefix
    (-1 when seq 0 is missing) and `stored_through_hash` the hash stored for it, which the arbiter compares with
    its own to detect a forked or altered chain. `conflicts` lists seqs for which a copy with different content
    was offered: the stored one is kept, the offered one is refused and will never be acknowledged otherwise.
    """

    schema_version: int = SCHEMA_VERSION
    mec_id: str
    stored_through_seq: int = Field(ge=-1)
    stored_through_hash: str | None = None
    highest_seq: int | None = Field(default=None, ge=0, description="None while nothing of this MEC is stored")
    missing: tuple[SeqRange, ...] = ()
    missing_truncated: bool = Field(default=False, description="True when only the first ranges are listed")
    conflicts: tuple[int, ...] = ()
    records: int = Field(ge=0, description="Records of this MEC stored")
    wall_time_unix_s: float


class AuditCheckpoint(WireModel):
    """A MEC's statement of its chain's head (seq, hash, count), signed: a later truncation or rewrite of the
    stored chain cannot reach it again without the MEC's key (signed tree heads, as in RFC 6962)."""

    schema_version: int = SCHEMA_VERSION
    mec_id: str
    seq: int = Field(ge=0, description="Sequence number of the chain's head")
    head_hash: str
    count: int = Field(ge=1, description="Records this MEC has sealed through `seq` (seq + 1: the chain is gap-free)")
    run_id: str | None = None
    final: bool = Field(default=False, description="Published at the end of a run (or at shutdown)")
    wall_time_unix_s: float


class SignedAuditRecord(WireModel):
    """What a MEC publishes on `audit/<mec_id>`: the record and its envelope (signed over the record's hash)."""

    envelope: Envelope
    record: AuditRecord


class SignedAuditAck(WireModel):
    """What cloud-audit publishes on `audit-ack/<mec_id>` (signed over the ack's canonical JSON)."""

    envelope: Envelope
    ack: AuditAck


class SignedCheckpoint(WireModel):
    """What a MEC publishes on `audit-checkpoint/<mec_id>` (signed over the checkpoint's canonical JSON)."""

    envelope: Envelope
    checkpoint: AuditCheckpoint


def signed_record_bytes(envelope: Envelope, body: bytes) -> bytes:
    """A SignedAuditRecord's JSON from a record already encoded (the arbiter's stored form), without re-encoding."""
    return b'{"envelope":' + envelope.model_dump_json().encode("utf-8") + b',"record":' + body + b"}"
