"""Unit tests of the pure chain bookkeeping: SeqRanges against a plain set, ChainMonitor states and gap changes."""

from __future__ import annotations

import pytest
from cloud_audit.domain.chain import MAX_ACK_RANGES, ChainMonitor, GapChange, SeqRanges
from hypothesis import given, settings
from hypothesis import strategies as st


def _gaps_of(numbers: set[int]) -> list[tuple[int, int]]:
    if not numbers:
        return []
    gaps, start = [], None
    for n in range(max(numbers) + 1):
        if n not in numbers and start is None:
            start = n
        if n in numbers and start is not None:
            gaps.append((start, n - 1))
            start = None
    return gaps


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 60), st.integers(0, 8)), max_size=30))
def test_seq_ranges_behave_like_a_set(additions: list[tuple[int, int]]) -> None:
    ranges, model = SeqRanges(), set()
    for first, length in additions:
        new = ranges.add_range(first, first + length)
        wanted = set(range(first, first + length + 1))
        assert new == len(wanted - model)
        model |= wanted
    assert len(ranges) == len(model)
    assert all((n in ranges) == (n in model) for n in range(80))
    assert ranges.missing() == _gaps_of(model)
    stored = ranges.ranges
    assert all(b + 1 < c for (_, b), (c, _) in zip(stored, stored[1:], strict=False))  # disjoint, not touching
    assert ranges.highest == (max(model) if model else None)
    through = -1
    while through + 1 in model:
        through += 1
    assert ranges.through() == through


def test_missing_up_to_a_bound_and_limited() -> None:
    ranges = SeqRanges([(2, 3), (6, 6), (9, 10)])
    assert ranges.missing() == [(0, 1), (4, 5), (7, 8)]
    assert ranges.missing(upto=12) == [(0, 1), (4, 5), (7, 8), (11, 12)]
    assert ranges.missing(upto=4) == [(0, 1), (4, 4)]
    assert ranges.missing(limit=2) == [(0, 1), (4, 5)]
    assert SeqRanges().missing() == [] and SeqRanges().through() == -1


def test_bad_ranges_are_refused() -> None:
    with pytest.raises(ValueError):
        SeqRanges().add_range(5, 4)
    with pytest.raises(ValueError):
        SeqRanges().add(-1)


def test_monitor_reports_gaps_opening_and_filling() -> None:
    monitor = ChainMonitor()
    assert monitor.stored([("m", 0), ("m", 1)]) == []
    assert monitor.stored([("m", 5)]) == [GapChange("m", 2, 4, opened=True)]
    assert monitor.stored([("m", 3)]) == [GapChange("m", 3, 3, opened=False)]
    assert monitor.stored([("m", 2), ("m", 4), ("m", 9), ("m", 5)]) == [
        GapChange("m", 6, 8, opened=True),
        GapChange("m", 2, 2, opened=False),
        GapChange("m", 4, 4, opened=False),
    ]
    assert monitor.stored([("m", 6), ("m", 7), ("m", 8)]) == [GapChange("m", 6, 8, opened=False)]
    state = monitor.state("m")
    assert (state.records, state.stored_through_seq, state.highest_seq, state.missing) == (10, 9, 9, ())


def test_monitor_state_of_an_unknown_mec_is_empty_and_states_cover_every_mec() -> None:
    monitor = ChainMonitor()
    monitor.load([("b", 0, 4), ("a", 3, 3)])
    empty = monitor.state("zzz")
    assert (empty.records, empty.stored_through_seq, empty.highest_seq, empty.missing) == (0, -1, None, ())
    assert [s.mec_id for s in monitor.states()] == ["a", "b"]
    a = monitor.state("a")
    assert (a.stored_through_seq, a.missing, a.missing_count) == (-1, ((0, 2),), 3)


def test_monitor_truncates_many_missing_ranges_but_counts_them_all() -> None:
    monitor = ChainMonitor()
    monitor.stored(("m", 2 * i + 1) for i in range(MAX_ACK_RANGES + 10))  # every even seq missing
    state = monitor.state("m")
    assert len(state.missing) == MAX_ACK_RANGES and state.missing_truncated
    assert state.missing_count == MAX_ACK_RANGES + 10


def test_monitor_remembers_conflicts_once() -> None:
    monitor = ChainMonitor()
    monitor.conflict("m", 4)
    monitor.conflict("m", 4)
    monitor.conflict("m", 2)
    assert monitor.state("m").conflicts == (2, 4)
