"""Unit tests of chain verification (pure): the fast re-hash equals compute_hash; links, gaps and edits are found."""

from __future__ import annotations

import bisect

from cloud_audit.domain.verify import ChainRow, body_hash_ok, diagnose, merge_slices, verify_chains
from cloud_audit.samples import sample_records
from cloud_audit.store import canonical_json
from hypothesis import given, settings
from hypothesis import strategies as st
from mindcavs_proto import GENESIS_HASH, AuditRecord, compute_hash, seal


def row(record: AuditRecord, body: str | None = None) -> ChainRow:
    return ChainRow(
        record.mec_id, record.seq, record.hash, record.prev_hash, body or canonical_json(record), record.run_id
    )


class MemoryLookup:
    """Stored records of other runs, by (mec_id, seq)."""

    def __init__(self, rows: list[ChainRow]) -> None:
        self.rows = {(r.mec_id, r.seq): r for r in rows}

    def _seqs(self, mec_id: str) -> list[int]:
        return sorted(s for m, s in self.rows if m == mec_id)

    def below(self, mec_id: str, seq: int) -> ChainRow | None:
        seqs = self._seqs(mec_id)
        i = bisect.bisect_left(seqs, seq)
        return self.rows[(mec_id, seqs[i - 1])] if i else None

    def above(self, mec_id: str, seq: int) -> ChainRow | None:
        seqs = self._seqs(mec_id)
        i = bisect.bisect_right(seqs, seq)
        return self.rows[(mec_id, seqs[i])] if i < len(seqs) else None

    def between(self, mec_id: str, low: int, high: int) -> list[ChainRow]:
        return [self.rows[(mec_id, s)] for s in self._seqs(mec_id) if low < s < high]


NOTHING = MemoryLookup([])


@settings(max_examples=60, deadline=None)
@given(rationale=st.text(max_size=40), vehicle=st.text(min_size=1, max_size=8), t=st.floats(0, 1e6))
def test_the_fast_rehash_of_the_stored_body_is_compute_hash(rationale: str, vehicle: str, t: float) -> None:
    base = sample_records("run-1", 2)[1]  # a PLAN with context: nested objects, plans, lists
    record = seal(base.model_copy(update={"rationale": rationale, "vehicle_id": vehicle, "sim_time_s": t}))
    body = canonical_json(record)
    assert body_hash_ok(body, compute_hash(record))
    assert diagnose(body, record.hash) is None
    assert not body_hash_ok(body, "0" * 64)


def test_a_sound_chain_verifies_and_summarises_its_head() -> None:
    records = sample_records("run-1", 20)
    report = verify_chains([row(r) for r in records], NOTHING)
    assert report.ok and report.records == 20 and report.first_bad is None
    assert [(c.mec_id, c.records, c.first_seq, c.last_seq, c.head_hash) for c in report.chains] == [
        ("mec-1", 20, 0, 19, records[-1].hash)
    ]


def test_an_edited_body_is_reported_at_its_seq() -> None:
    records = sample_records("run-1", 10)
    rows = [row(r) for r in records]
    rows[6] = row(records[6], canonical_json(records[6]).replace(" for V", " by V"))

    report = verify_chains(rows, NOTHING)

    assert not report.ok and report.first_bad is not None
    assert (report.first_bad.seq, report.first_bad.kind) == (6, "bad_hash")
    assert [p.seq for p in report.problems] == [6]


def test_a_resealed_record_breaks_the_link_to_its_successor_and_is_reported_at_its_own_seq() -> None:
    records = sample_records("run-1", 10)
    resealed = seal(records[4].model_copy(update={"rationale": "rewritten and resealed"}))
    rows = [row(r) for r in records]
    rows[4] = row(resealed)

    report = verify_chains(rows, NOTHING)

    assert [(p.seq, p.kind) for p in report.problems] == [(4, "link_broken")]


def test_a_non_canonical_body_with_the_right_content_is_still_reported() -> None:
    records = sample_records("run-1", 3)
    spaced = canonical_json(records[1]).replace(",", ", ", 1)
    report = verify_chains([row(records[0]), row(records[1], spaced), row(records[2])], NOTHING)
    assert [(p.seq, p.kind) for p in report.problems] == [(1, "not_canonical")]


def test_an_unreadable_body_is_reported() -> None:
    records = sample_records("run-1", 2)
    report = verify_chains([row(records[0]), row(records[1], '{"not":"a record"}')], NOTHING)
    assert [(p.seq, p.kind) for p in report.problems] == [(1, "unreadable")]


def test_gaps_inside_before_and_the_genesis_are_checked() -> None:
    records = sample_records("run-1", 10)
    rows = [row(r) for r in records if r.seq not in (0, 1, 5, 6)]

    report = verify_chains(rows, NOTHING)

    assert report.missing == [("mec-1", 0, 1), ("mec-1", 5, 6)]
    assert [(p.seq, p.kind) for p in report.problems] == [(0, "missing"), (5, "missing")]
    assert report.first_bad is not None and report.first_bad.seq == 0


def test_a_wrong_genesis_is_reported() -> None:
    first = seal(sample_records("run-1", 1)[0].model_copy(update={"prev_hash": "1" * 64}))
    report = verify_chains([row(first)], NOTHING)
    assert [(p.seq, p.kind) for p in report.problems] == [(0, "bad_genesis")]


def test_records_of_other_runs_interleaved_in_the_chain_are_used_for_links_and_gaps() -> None:
    chain = sample_records("run-1", 12)
    other = {3, 4, 5, 10}  # seqs recorded for another run (the arbiter's chain runs across runs)
    others = [row(r.model_copy(update={"run_id": "run-2"})) for r in chain if r.seq in other]
    # Same hashes: the run id is part of the hashed content, so re-seal the other run's records in one chain.
    rebuilt, prev = [], chain[0].prev_hash
    for r in chain:
        sealed = seal(r.model_copy(update={"prev_hash": prev, "run_id": "run-2" if r.seq in other else "run-1"}))
        rebuilt.append(sealed)
        prev = sealed.hash
    mine = [row(r) for r in rebuilt if r.seq not in other]
    others = [row(r) for r in rebuilt if r.seq in other]

    assert verify_chains(mine, MemoryLookup(others)).ok

    # The other run's record next to ours was altered: our link to it breaks, reported at its seq.
    tampered = [o if o.seq != 5 else ChainRow(o.mec_id, 5, "e" * 64, o.prev_hash, o.body, "run-2") for o in others]
    report = verify_chains(mine, MemoryLookup(tampered))
    assert (5, "link_broken") in [(p.seq, p.kind) for p in report.problems]

    # Seq 4, between two other-run records, is missing: it could have been one of ours.
    report = verify_chains(mine, MemoryLookup([o for o in others if o.seq != 4]))
    assert report.missing == [("mec-1", 4, 4)]


def test_the_successor_of_the_last_record_checks_the_head() -> None:
    records = sample_records("run-1", 6)
    resealed_head = seal(records[3].model_copy(update={"rationale": "forged head"}))
    successor = records[4].model_copy(update={"run_id": "run-2"})  # hash no longer matters: only its prev_hash
    report = verify_chains([row(r) for r in records[:3]] + [row(resealed_head)], MemoryLookup([row(successor)]))
    assert (3, "link_broken") in [(p.seq, p.kind) for p in report.problems]


def test_several_mecs_are_verified_separately_and_first_bad_is_the_lowest_key() -> None:
    a = sample_records("run-1", 5, mec_id="mec-a")
    b = sample_records("run-1", 5, mec_id="mec-b")
    rows = [row(r) for r in a] + [row(r) for r in b if r.seq != 2]
    report = verify_chains(rows, NOTHING)
    assert [c.mec_id for c in report.chains] == ["mec-a", "mec-b"]
    assert report.first_bad is not None and (report.first_bad.mec_id, report.first_bad.seq) == ("mec-b", 2)


def test_deep_mode_finds_the_same_problems() -> None:
    records = sample_records("run-1", 8)
    rows = [row(r) for r in records]
    rows[2] = row(records[2], canonical_json(records[2]).replace(" for V", " by V"))
    assert [(p.seq, p.kind) for p in verify_chains(rows, NOTHING, deep=True).problems] == [(2, "bad_hash")]
    assert verify_chains([row(r) for r in records], NOTHING, deep=True).ok


def _three_runs() -> list[AuditRecord]:
    """One MEC's chain over three runs: seqs 0-5 of run-0, 6-29 of run-1, 30-35 of run-2."""
    chain, prev = [], GENESIS_HASH
    for r in sample_records("run", 36):
        run_id = "run-0" if r.seq < 6 else "run-1" if r.seq < 30 else "run-2"
        sealed = seal(r.model_copy(update={"prev_hash": prev, "run_id": run_id}))
        chain.append(sealed)
        prev = sealed.hash
    return chain


def _tampered(chain: list[AuditRecord], seq: int, how: str) -> list[ChainRow]:
    rows = [row(r) for r in chain]
    if how == "edit":
        rows[seq] = row(chain[seq], canonical_json(chain[seq]).replace(" for V", " by V"))
    elif how == "reseal":
        rows[seq] = row(seal(chain[seq].model_copy(update={"rationale": "rewritten and resealed"})))
    elif how == "garbage":
        rows[seq] = row(chain[seq], '{"not":"a record"}')
    return rows


@settings(max_examples=120, deadline=None)
@given(
    cuts=st.sets(st.integers(7, 29), min_size=1, max_size=4),
    near_cut=st.booleans(),
    offset=st.integers(-1, 1),
    anywhere=st.integers(0, 35),
    how=st.sampled_from(["none", "edit", "reseal", "garbage"]),
)
def test_a_run_verified_in_slices_reports_exactly_what_it_reports_in_one_piece(
    cuts: set[int], near_cut: bool, offset: int, anywhere: int, how: str
) -> None:
    # Half the cases tamper with a row at a slice boundary, where both slices see it.
    seq = min(cuts) + offset if near_cut else anywhere
    rows = _tampered(_three_runs(), seq, how)
    everything = MemoryLookup(rows)
    mine = [r for r in rows if r.run_id == "run-1"]
    whole = verify_chains(mine, everything)

    bounds = [6, *sorted(cuts), 30]
    slices = [(low, high - 1) for low, high in zip(bounds, bounds[1:], strict=False)]
    parts = [
        ("mec-1", low, high, verify_chains([r for r in mine if low <= r.seq <= high], everything))
        for low, high in slices
    ]
    merged = merge_slices(parts)

    def findings(report):
        return [(p.mec_id, p.seq, p.kind, p.detail) for p in report.problems]

    assert findings(merged) == findings(whole)
    assert (merged.records, merged.missing, merged.chains) == (whole.records, whole.missing, whole.chains)
    # Found: a changed row of the run or next to it; a resealed one only where its successor's link is checked.
    last_found = 29 if how == "reseal" else 30
    assert merged.ok == (how == "none" or not 5 <= seq <= last_found)
