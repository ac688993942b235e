"""A fixed, seeded set of batches gives exactly the decisions recorded before the arbiter was optimised."""

from __future__ import annotations

import json

from .golden import GOLDEN, generate


def test_decisions_are_the_golden_ones():
    expected = [json.loads(line) for line in GOLDEN.read_text().splitlines()]
    actual = json.loads(json.dumps(generate()))  # the same JSON round trip as the file
    assert len(actual) == len(expected)
    kinds = {row["decision"]["kind"] for row in expected}
    assert kinds == {"ACK", "PLAN", "NACK"}  # the set exercises every outcome
    for number, (got, want) in enumerate(zip(actual, expected, strict=True), start=1):
        assert got == want, f"decision {number} ({want['case']}, {want['decision']['request_id']}) differs"
