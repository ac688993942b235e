"""Chain verification: every record re-hashed, every prev_hash link and every gap checked (pure, no database).

The store keeps each record's body as its canonical encoding (sorted-key compact JSON) *with* the hash, so the
bytes `mindcavs_proto.canonical_bytes` hashes are the body with its top-level `"hash"` member cut out. Hashing
those bytes is `mindcavs_proto.compute_hash` of the record, byte for byte (tests hold the two together), at a
tenth of the cost of parsing the record. Whatever fails that fast check is parsed and re-hashed with
`compute_hash` to say what is wrong with it; `deep=True` does that for every record.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple, Protocol

from mindcavs_proto import GENESIS_HASH, AuditRecord, compute_hash
from mindcavs_proto.security import canonical_json
from pydantic import ValidationError

ProblemKind = Literal[
    "bad_hash", "not_canonical", "unreadable", "link_broken", "bad_genesis", "missing",
    # against the MECs' signed checkpoints (domain.checkpoints)
    "bad_checkpoint", "truncated", "checkpoint_mismatch", "no_final_checkpoint",
]
MAX_PROBLEMS = 1000  # problems listed in one report (all are counted)


class ChainRow(NamedTuple):
    """What verification needs of one stored record (a tuple: a run's rows are made by the hundred thousand)."""

    mec_id: str
    seq: int
    hash: str
    prev_hash: str
    body: str | bytes  # UTF-8 bytes when read for verification: hashed without a copy
    run_id: str = ""


@dataclass(frozen=True, order=True)
class Problem:
    """One thing wrong in a chain, at a sequence number."""

    mec_id: str
    seq: int
    kind: ProblemKind
    detail: str = field(compare=False)


@dataclass(frozen=True)
class ChainSummary:
    mec_id: str
    records: int
    first_seq: int
    last_seq: int
    head_hash: str


@dataclass
class ChainReport:
    """Outcome of verifying some chains (e.g. a run's records of every MEC)."""

    records: int = 0
    problems: list[Problem] = field(default_factory=list)
    missing: list[tuple[str, int, int]] = field(default_factory=list)  # (mec_id, first, last)
    chains: list[ChainSummary] = field(default_factory=list)
    # Filled by the store from domain.checkpoints: the run's checkpoints and, per MEC, whether its records
    # are covered by a valid checkpoint or record signature under a trusted root (False for unsigned chains).
    checkpoints: list[Any] = field(default_factory=list)
    authenticated: dict[str, bool] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def first_bad(self) -> Problem | None:
        return min(self.problems) if self.problems else None


def body_hash_ok(body: str | bytes, hash_: str) -> bool:
    """Whether the canonical body, cut of its `"hash":"<hash_>"` member, hashes to `hash_` (the fast path)."""
    if isinstance(body, str):
        body = body.encode("utf-8")
    member = b',"hash":"' + hash_.encode("ascii", "replace") + b'"'
    i = body.find(member)
    if i < 0:
        return False
    # The two sides of the member are hashed in place: no new string of the body is made.
    view = memoryview(body)
    digest = hashlib.sha256(view[:i])
    digest.update(view[i + len(member) :])
    return digest.hexdigest() == hash_


def diagnose(body: str | bytes, hash_: str) -> tuple[ProblemKind, str] | None:
    """Re-hash the parsed record with mindcavs_proto.compute_hash; None if the hash is right and the body canonical."""
    try:
        record = AuditRecord.model_validate_json(body)
    except ValidationError as exc:
        return "unreadable", f"body is not an AuditRecord: {exc.error_count()} error(s)"
    actual = compute_hash(record)
    if actual != hash_ or record.hash != hash_:
        return "bad_hash", f"content hashes to {actual}, stored hash is {hash_}"
    stored = body.encode("utf-8") if isinstance(body, str) else body
    if stored != canonical_json(record.model_dump(mode="json")):  # e.g. members in another order
        return "not_canonical", "content verifies but the stored bytes are not its canonical encoding"
    return None


def _check_row(row: ChainRow, deep: bool) -> tuple[ProblemKind, str] | None:
    if not deep and body_hash_ok(row.body, row.hash):
        return None
    return diagnose(row.body, row.hash)


class Lookup(Protocol):
    """Stored records around the ones being verified (other runs' records of the same chains)."""

    def below(self, mec_id: str, seq: int) -> ChainRow | None:
        """The stored record with the highest seq below `seq`, if any."""

    def above(self, mec_id: str, seq: int) -> ChainRow | None:
        """The stored record with the lowest seq above `seq`, if any."""

    def between(self, mec_id: str, low: int, high: int) -> list[ChainRow]:
        """Every stored record with low < seq < high, in seq order."""


def verify_chains(rows: Iterable[ChainRow], lookup: Lookup, deep: bool = False) -> ChainReport:
    """Verify records given in (mec_id, seq) order, with their chains' neighbours found through `lookup`.

    Each MEC's records are walked (streaming) together with the stored records just below the first, just
    above the last and between any two that are not consecutive, so every link touching one of them and
    every gap that could hide one of them is checked. A broken link between k and k+1 is reported at k:
    the successor's own hash verifies and covers the prev_hash it sealed, so it is record k that changed.
    """
    report = ChainReport()
    problems: set[Problem] = set()
    last: ChainRow | None = None  # the previous row walked in the current chain (own or neighbour)
    last_mine = False
    own_first: ChainRow | None = None
    own_last: ChainRow | None = None
    own_count = 0

    def visit(row: ChainRow, mine: bool, adjacent: bool) -> None:
        nonlocal last, last_mine
        note = "" if mine else f" (record of run {row.run_id})"
        if adjacent:
            found = _check_row(row, deep)
            if found:
                problems.add(Problem(row.mec_id, row.seq, found[0], found[1] + note))
            if row.seq == 0 and row.prev_hash != GENESIS_HASH:
                detail = f"seq 0 must follow the genesis hash, has {row.prev_hash}{note}"
                problems.add(Problem(row.mec_id, 0, "bad_genesis", detail))
        if last is not None:
            if row.seq == last.seq + 1:
                if row.prev_hash != last.hash and (mine or last_mine):
                    detail = f"hash {last.hash} differs from prev_hash {row.prev_hash} sealed in seq {row.seq}"
                    problems.add(Problem(row.mec_id, last.seq, "link_broken", detail))
            else:
                report.missing.append((row.mec_id, last.seq + 1, row.seq - 1))
        last, last_mine = row, mine

    def finish() -> None:
        nonlocal last
        if own_first is None or own_last is None:
            return
        above = lookup.above(own_last.mec_id, own_last.seq)
        if above is not None:
            visit(above, False, True)
        report.chains.append(ChainSummary(own_last.mec_id, own_count, own_first.seq, own_last.seq, own_last.hash))
        last = None

    for row in rows:
        # The usual row: the next of its chain after one of this run, linked to it, hashing right. Checked
        # here without the bookkeeping of `visit`; any doubt falls through to it, which checks all again.
        if (
            not deep
            and last is own_last is not None
            and row.seq == own_last.seq + 1
            and row.mec_id == own_last.mec_id
            and row.prev_hash == own_last.hash
            and body_hash_ok(row.body, row.hash)
        ):
            report.records += 1
            own_last = last = row
            own_count += 1
            continue
        report.records += 1
        if own_last is None or own_last.mec_id != row.mec_id:
            finish()
            own_first, own_count = row, 0
            below = lookup.below(row.mec_id, row.seq)
            if below is not None:
                visit(below, False, True)
            elif row.seq > 0:
                report.missing.append((row.mec_id, 0, row.seq - 1))
        elif row.seq > own_last.seq + 1:
            others = lookup.between(row.mec_id, own_last.seq, row.seq)
            for j, other in enumerate(others):
                visit(other, False, j in (0, len(others) - 1))
        visit(row, True, True)
        own_last = row
        own_count += 1
    finish()
    for mec_id, first, last_seq in report.missing:
        span = f"seq {first}..{last_seq}" if last_seq > first else f"seq {first}"
        problems.add(Problem(mec_id, first, "missing", f"{span} not stored"))
    report.missing.sort()
    report.problems = sorted(problems)
    return report


def merge_slices(parts: list[tuple[str, int, int, ChainReport]]) -> ChainReport:
    """One report from reports of (mec_id, low, high) slices of a run whose chains have no gap inside the run.

    Each slice was verified with its neighbours (the rows just outside it), so every link across a boundary
    was checked by both sides. A finding about a row inside another slice is left to that slice, which
    walked the row as its own (the link from k to k+1 is reported at k, by the slice that holds k); findings
    about rows of other runs next to the run are kept, as a verification in one piece reports them.
    """
    ranges: dict[str, list[tuple[int, int]]] = {}
    for mec_id, low, high, _ in parts:
        ranges.setdefault(mec_id, []).append((low, high))

    def elsewhere(problem: Problem, mec_id: str, low: int, high: int) -> bool:
        if problem.mec_id != mec_id or low <= problem.seq <= high:
            return False
        return any(a <= problem.seq <= b for a, b in ranges[mec_id])

    merged = ChainReport()
    problems: set[Problem] = set()
    missing: set[tuple[str, int, int]] = set()
    heads: dict[str, ChainSummary] = {}
    for mec_id, low, high, part in parts:
        merged.records += part.records
        problems.update(p for p in part.problems if not elsewhere(p, mec_id, low, high))
        missing.update(part.missing)
        for chain in part.chains:
            before = heads.get(chain.mec_id)
            if before is None:
                heads[chain.mec_id] = chain
                continue
            upper = chain if chain.last_seq > before.last_seq else before
            heads[chain.mec_id] = ChainSummary(
                chain.mec_id, before.records + chain.records, min(before.first_seq, chain.first_seq),
                upper.last_seq, upper.head_hash,
            )
    merged.chains = sorted(heads.values(), key=lambda c: c.mec_id)
    merged.missing = sorted(missing)
    merged.problems = sorted(problems)
    return merged
