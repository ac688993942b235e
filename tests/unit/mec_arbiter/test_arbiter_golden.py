"""A fixed, seeded set of batches gives exactly the decisions (and audit context) recorded before optimising."""

from __future__ import annotations

import json

from mec_arbiter.domain import redecide
from mindcavs_proto import compute_hash

from .golden import GOLDEN, generate


def test_decisions_are_the_golden_ones():
    expected = [json.loads(line) for line in GOLDEN.read_text().splitlines()]
    live = generate(with_records=True)
    records = [row.pop("record") for row in live]
    actual = json.loads(json.dumps(live))  # the same JSON round trip as the file
    assert len(actual) == len(expected)
    kinds = {row["decision"]["kind"] for row in expected}
    assert kinds == {"ACK", "PLAN", "NACK"}  # the set exercises every outcome
    for number, (got, want) in enumerate(zip(actual, expected, strict=True), start=1):
        assert got == want, f"decision {number} ({want['case']}, {want['decision']['request_id']}) differs"
    # The arbiter seals with shared canonical fragments: every hash is the plain canonical encoding's.
    assert all(record.hash == compute_hash(record) for record in records)
    # Each record alone re-decides to the same decision (redecide has no occupancy cache: the uncached path).
    for record in records:
        replayed = redecide(record)
        assert (replayed.kind, replayed.effective_step, replayed.rationale) == (
            record.kind,
            record.effective_step,
            record.rationale,
        ), record.request_id
        assert getattr(replayed, "approved_plan", None) == record.approved_plan, record.request_id
        assert replayed.verdict == record.verdict, record.request_id
