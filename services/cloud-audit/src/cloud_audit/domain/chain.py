"""Which sequence numbers of each MEC's chain are stored: gap bookkeeping behind acknowledgements and /health."""

from __future__ import annotations

import bisect
import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

MAX_ACK_RANGES = 1000  # missing ranges listed in one ack; more are flagged as truncated
MAX_CONFLICTS_KEPT = 100  # most recent conflicting seqs remembered per MEC


class SeqRanges:
    """A set of non-negative integers kept as sorted, disjoint, non-adjacent inclusive ranges."""

    def __init__(self, ranges: Iterable[tuple[int, int]] = ()) -> None:
        self._firsts: list[int] = []
        self._lasts: list[int] = []
        self.count = 0
        for first, last in ranges:
            self.add_range(first, last)

    def __contains__(self, seq: int) -> bool:
        i = bisect.bisect_right(self._firsts, seq) - 1
        return i >= 0 and self._lasts[i] >= seq

    def __len__(self) -> int:
        return self.count

    @property
    def ranges(self) -> list[tuple[int, int]]:
        return list(zip(self._firsts, self._lasts, strict=True))

    @property
    def highest(self) -> int | None:
        return self._lasts[-1] if self._lasts else None

    def add(self, seq: int) -> bool:
        """Add one number; False if it was already present."""
        return self.add_range(seq, seq) == 1

    def add_range(self, first: int, last: int) -> int:
        """Add [first, last]; returns how many numbers were new."""
        if first > last or first < 0:
            raise ValueError(f"bad range [{first}, {last}]")
        # Ranges that overlap or touch [first, last] (indexes lo..hi-1) are merged into one.
        lo = bisect.bisect_left(self._lasts, first - 1)
        hi = bisect.bisect_right(self._firsts, last + 1)
        covered = sum(max(0, min(last, self._lasts[i]) - max(first, self._firsts[i]) + 1) for i in range(lo, hi))
        merged_first = min(first, self._firsts[lo]) if lo < hi else first
        merged_last = max(last, self._lasts[hi - 1]) if lo < hi else last
        self._firsts[lo:hi] = [merged_first]
        self._lasts[lo:hi] = [merged_last]
        new = (last - first + 1) - covered
        self.count += new
        return new

    def missing(self, upto: int | None = None, limit: int | None = None) -> list[tuple[int, int]]:
        """The gaps in [0, upto] (default: up to the highest number), at most `limit` of them."""
        top = self.highest if upto is None else upto
        gaps: list[tuple[int, int]] = []
        if top is None:
            return gaps
        expected = 0
        for first, last in zip(self._firsts, self._lasts, strict=True):
            if first > top:
                break
            if first > expected:
                gaps.append((expected, first - 1))
                if limit is not None and len(gaps) >= limit:
                    return gaps
            expected = last + 1
        if expected <= top:
            gaps.append((expected, top))
        return gaps[:limit] if limit is not None else gaps

    def through(self) -> int:
        """The end of the prefix starting at 0 with no gap; -1 when 0 is absent."""
        if not self._firsts or self._firsts[0] != 0:
            return -1
        return self._lasts[0]


@dataclass(frozen=True)
class ChainState:
    """One MEC's chain as stored: what an AuditAck and /health report."""

    mec_id: str
    records: int
    highest_seq: int | None
    stored_through_seq: int
    missing: tuple[tuple[int, int], ...]
    missing_count: int
    missing_truncated: bool
    conflicts: tuple[int, ...]


@dataclass(frozen=True)
class GapChange:
    """Sequence numbers of one MEC that went missing, or that filled a gap, as records were stored (for the log).

    `opened`: [first, last] is a new gap (a record arrived beyond the highest stored seq, skipping these);
    otherwise [first, last] were missing and are stored now (a resend or a late arrival filled them).
    """

    mec_id: str
    first: int
    last: int
    opened: bool


def _as_ranges(numbers: Iterable[int]) -> list[tuple[int, int]]:
    ranges: list[tuple[int, int]] = []
    for n in sorted(numbers):
        if ranges and n == ranges[-1][1] + 1:
            ranges[-1] = (ranges[-1][0], n)
        else:
            ranges.append((n, n))
    return ranges


class ChainMonitor:
    """Thread-safe per-MEC view of the stored sequence numbers, fed by the writer after each commit."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._chains: dict[str, SeqRanges] = {}
        self._conflicts: dict[str, deque[int]] = {}

    def load(self, islands: Iterable[tuple[str, int, int]]) -> None:
        """Start from the stored ranges (mec_id, first, last), e.g. read from the database at start."""
        with self._lock:
            for mec_id, first, last in islands:
                self._chains.setdefault(mec_id, SeqRanges()).add_range(first, last)

    def stored(self, keys: Iterable[tuple[str, int]]) -> list[GapChange]:
        """Note committed (mec_id, seq) keys; returns the gaps this opened and the missing seqs it filled."""
        by_mec: dict[str, list[int]] = {}
        for mec_id, seq in keys:
            by_mec.setdefault(mec_id, []).append(seq)
        changes: list[GapChange] = []
        with self._lock:
            for mec_id, seqs in sorted(by_mec.items()):
                chain = self._chains.setdefault(mec_id, SeqRanges())
                before = chain.highest if chain.highest is not None else -1
                filled: list[int] = []
                for first, last in _as_ranges(set(seqs)):
                    # Beyond the highest stored seq (the usual case) a whole range is added at once; below it
                    # each seq is added alone, to know which ones filled a gap.
                    filled += [seq for seq in range(first, min(last, before - 1) + 1) if chain.add(seq)]
                    if last >= before:
                        chain.add_range(max(first, before), last)
                opened = [(a, b) for a, b in chain.missing() if a > before]
                changes += [GapChange(mec_id, a, b, True) for a, b in opened]
                changes += [GapChange(mec_id, a, b, False) for a, b in _as_ranges(filled)]
        return changes

    def conflict(self, mec_id: str, seq: int) -> None:
        """Note that a copy with other content was offered for a stored (mec_id, seq)."""
        with self._lock:
            kept = self._conflicts.setdefault(mec_id, deque(maxlen=MAX_CONFLICTS_KEPT))
            if seq not in kept:
                kept.append(seq)

    def mec_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._chains)

    def state(self, mec_id: str) -> ChainState:
        """The stored state of one MEC's chain (empty if nothing of it is stored)."""
        with self._lock:
            chain = self._chains.get(mec_id, SeqRanges())
            gaps = chain.missing(limit=MAX_ACK_RANGES + 1)
            all_gaps_count = sum(b - a + 1 for a, b in chain.missing()) if len(gaps) > MAX_ACK_RANGES else None
            conflicts = tuple(sorted(self._conflicts.get(mec_id, ())))
            missing_count = all_gaps_count if all_gaps_count is not None else sum(b - a + 1 for a, b in gaps)
            return ChainState(
                mec_id=mec_id,
                records=len(chain),
                highest_seq=chain.highest,
                stored_through_seq=chain.through(),
                missing=tuple(gaps[:MAX_ACK_RANGES]),
                missing_count=missing_count,
                missing_truncated=len(gaps) > MAX_ACK_RANGES,
                conflicts=conflicts,
            )

    def states(self) -> list[ChainState]:
        return [self.state(mec_id) for mec_id in self.mec_ids()]
