"""Predicted occupancies of the other vehicles packed into arrays, and the pairwise safety rules against them."""

from __future__ import annotations

import bisect
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

from .kernels import HELD_EPS_M, pair_first_hits
from .occupancy import Occupancy, OccupancyBatch

_ARANGE = np.arange(1 << 12)  # 0, 1, 2, ... (column indices, sliced)
_CHUNK_ELEMENTS = 8192  # (pairs x columns) per chunk of the batch check: 64 kB float arrays
_BLOCK = 8  # columns per block of the batch check's pair filter
_GRACE_EPS_M = 0.05  # [m] how much "no worse than at the start" may wobble (sampling, float noise)


@dataclass(frozen=True)
class SafetyRules:
    """When two occupancies are in conflict at a sample (docs/arbitration.md, "Validator").

    - same lane: they share a lane and |delta s| < d_safe (the paper's rule);
    - headway: they share a lane and |delta s| < vehicle_length + min_headway_s * follower speed + margin;
    - Euclidean: the closest centre distance (lateral intervals) < d_safe + margin.
    A pair already in conflict at its first common sample is tolerated while the conflict lasts
    without getting worse (a plan cannot undo where the vehicles already are; it must not make it worse).
    A *held* row (a side follower, `Traffic`) is taken at s_b' = min(s_b, s_own - sqrt(eucl_req^2 - dy^2))
    wherever dy < eucl_req and the own speed is at least the traffic's `held_min_speed_mps`: it stays just
    outside the Euclidean distance behind the plan, as its safety filter keeps it; every rule is then
    applied to s_b'.
    """

    d_safe_m: float = 5.0
    min_headway_s: float = 0.8
    vehicle_length_m: float = 5.0
    margin_m: float = 0.5


def held_s(s_b, dy, s_a, v_a, eucl_req: float, min_speed_mps: float):
    """Where a held row is taken (`SafetyRules`): elementwise, numpy arrays or floats alike."""
    row = np.sqrt(np.maximum(0.0, eucl_req * eucl_req - dy * dy)) + HELD_EPS_M
    holds = (dy < eucl_req) & (v_a >= min_speed_mps)
    return np.where(holds, np.minimum(s_b, s_a - row), s_b)


@dataclass(frozen=True)
class Prediction:
    """Predicted occupancy of another vehicle and where it came from ("plan" in D, or "state")."""

    vehicle_id: str
    occupancy: Occupancy
    source: str
    # the occupancy's six arrays as one float (6 x samples) array (see `pack`): `Traffic` then cuts one
    # slice per vehicle instead of six (lanes are small integers, exact as floats)
    packed: np.ndarray | None = None


def pack(occ: Occupancy) -> np.ndarray:
    """s, speed, lane_lo, lane_hi, y_lo, y_hi of `occ` stacked as float rows (the order `Traffic` reads)."""
    return np.stack([occ.s_m, occ.speed_mps, occ.lane_lo, occ.lane_hi, occ.y_lo_m, occ.y_hi_m]).astype(
        float, copy=False
    )


@dataclass(frozen=True)
class Conflict:
    """The first sample where a pair breaks a rule: which rule, when, in which lane, how close."""

    vehicle_id: str
    source: str
    rule: str  # "same_lane" | "headway" | "euclidean"
    t_s: float
    lane: int | None
    distance_m: float
    required_m: float

    def describe(self, start_time_s: float) -> str:
        what = "the approved plan of " if self.source == "plan" else ""
        when = f"t=+{self.t_s - start_time_s:.1f} s"
        if self.rule == "euclidean":
            return (
                f"conflict with {what}{self.vehicle_id} at {when} "
                f"(centre distance {self.distance_m:.1f} m < {self.required_m:.1f} m)"
            )
        label = "gap" if self.rule == "same_lane" else "headway"
        return (
            f"conflict with {what}{self.vehicle_id} in lane {self.lane} at {when} "
            f"({label} {self.distance_m:.1f} m < {self.required_m:.1f} m)"
        )


class Traffic:
    """The other vehicles over one step window [first_step, last_step], as (vehicles x steps) arrays.

    Built once per request and reused for every candidate plan the revision search checks.
    `held`: ids of the side followers among them (vehicles the validator predicts to stay behind the
    requester while it drives at least `held_min_speed_mps`, `SafetyRules`); their rows are marked in
    `self.held`.
    """

    def __init__(
        self,
        predictions: Sequence[Prediction],
        first_step: int,
        last_step: int,
        held: Collection[str] = (),
        held_min_speed_mps: float = math.inf,
    ) -> None:
        self.held_min_speed_mps = float(held_min_speed_mps)
        self.first_step = first_step
        self.last_step = last_step
        self.ids = tuple(p.vehicle_id for p in predictions)
        self.sources = tuple(p.source for p in predictions)
        n, t = len(predictions), last_step - first_step + 1
        self.valid_from = np.zeros(n, dtype=np.int64)  # first column where the prediction exists
        self.held = np.array([vid in held for vid in self.ids], dtype=np.int64) if held else np.zeros(n, np.int64)
        self._v_max: float | None = None
        self._init_derived(None)
        # Predictions that cover the whole window (nearly all: they are cached with headroom) are rows cut
        # straight out of their arrays, stacked in one call per array; the others are filled in below.
        covering = [p.occupancy.start_step <= first_step and p.occupancy.end_step >= last_step for p in predictions]
        if n and all(covering) and all(p.packed is not None for p in predictions):
            rows = np.stack(
                [
                    p.packed[:, first_step - p.occupancy.start_step : last_step - p.occupancy.start_step + 1]
                    for p in predictions
                ],
                axis=1,
            )  # (6, vehicles, steps): each array below is a contiguous block of it
            self.s, self.v, self.ylo, self.yhi = rows[0], rows[1], rows[4], rows[5]
            self.llo, self.lhi = rows[2].astype(np.int64), rows[3].astype(np.int64)
            return
        if n and all(covering):
            cuts = [
                (p.occupancy, first_step - p.occupancy.start_step, last_step - p.occupancy.start_step + 1)
                for p in predictions
            ]
            self.s = np.stack([o.s_m[lo:hi] for o, lo, hi in cuts])
            self.v = np.stack([o.speed_mps[lo:hi] for o, lo, hi in cuts])
            self.llo = np.stack([o.lane_lo[lo:hi] for o, lo, hi in cuts]).astype(np.int64, copy=False)
            self.lhi = np.stack([o.lane_hi[lo:hi] for o, lo, hi in cuts]).astype(np.int64, copy=False)
            self.ylo = np.stack([o.y_lo_m[lo:hi] for o, lo, hi in cuts]).astype(float, copy=False)
            self.yhi = np.stack([o.y_hi_m[lo:hi] for o, lo, hi in cuts]).astype(float, copy=False)
            return
        self.s = np.empty((n, t))
        self.v = np.empty((n, t))
        self.llo = np.empty((n, t), dtype=np.int64)
        self.lhi = np.empty((n, t), dtype=np.int64)
        self.ylo = np.empty((n, t))
        self.yhi = np.empty((n, t))
        for i, p in enumerate(predictions):
            occ = p.occupancy.window(first_step, last_step)
            off = occ.start_step - first_step
            self.valid_from[i] = max(0, off)
            lo = max(0, -off)
            cols = slice(max(0, off), max(0, off) + len(occ) - lo)
            for target, source in (
                (self.s, occ.s_m),
                (self.v, occ.speed_mps),
                (self.llo, occ.lane_lo),
                (self.lhi, occ.lane_hi),
                (self.ylo, occ.y_lo_m),
                (self.yhi, occ.y_hi_m),
            ):
                target[i, cols] = source[lo:]
                if off > 0:  # before the prediction exists: never conflicts (see `conflicts`)
                    target[i, :off] = source[lo]

    def _init_derived(self, changed: tuple[Traffic, int, str] | None) -> None:
        # (the traffic this one is `with_row` of, the changed row's index, "replace" | "insert" | "delete")
        self._changed = changed
        # batch check results against this traffic, by batch: {id(batch): (batch, rules, first hits)}
        self._batch_hits: dict[int, tuple[OccupancyBatch, SafetyRules, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def with_row(self, vehicle_id: str, prediction: Prediction | None) -> Traffic:
        """This traffic with `vehicle_id`'s row made from `prediction` instead (None: without that vehicle).

        The same arrays as building the traffic afresh from the changed predictions: rows stay in vehicle id
        order, and a row is a function of its prediction and the window alone. Joint revision changes one
        vehicle's plan per yield candidate; this redoes that one row, not the whole traffic.
        """
        at = bisect.bisect_left(self.ids, vehicle_id)
        present = at < len(self.ids) and self.ids[at] == vehicle_id
        if prediction is None and not present:
            return self
        out = object.__new__(Traffic)
        out.first_step, out.last_step = self.first_step, self.last_step
        out.held_min_speed_mps = self.held_min_speed_mps
        out._v_max = None
        out._init_derived((self, at, "replace" if present and prediction is not None else
                           "delete" if present else "insert"))
        names = ("s", "v", "llo", "lhi", "ylo", "yhi", "valid_from", "held")
        if prediction is None:
            out.ids = self.ids[:at] + self.ids[at + 1 :]
            out.sources = self.sources[:at] + self.sources[at + 1 :]
            for name in names:
                setattr(out, name, np.delete(getattr(self, name), at, axis=0))
            return out
        # a replaced or new row is not held (the validator marks state predictions only, a yield is a plan)
        row = (*_row(prediction.occupancy, self.first_step, self.last_step), 0)
        if present:
            out.ids = self.ids
            out.sources = (*self.sources[:at], prediction.source, *self.sources[at + 1 :])
            for name, value in zip(names, row, strict=True):
                array = getattr(self, name).copy()
                array[at] = value
                setattr(out, name, array)
            return out
        out.ids = (*self.ids[:at], vehicle_id, *self.ids[at:])
        out.sources = (*self.sources[:at], prediction.source, *self.sources[at:])
        for name, value in zip(names, row, strict=True):
            setattr(out, name, np.insert(getattr(self, name), at, value, axis=0))
        return out

    @property
    def v_max(self) -> float:
        """Fastest predicted speed of any vehicle in the window (0 when empty)."""
        if self._v_max is None:
            self._v_max = float(self.v.max()) if self.v.size else 0.0
        return self._v_max

    def subset(self, keep: np.ndarray) -> Traffic:
        """Only the rows in `keep` (a boolean mask)."""
        out = object.__new__(Traffic)
        out.first_step, out.last_step = self.first_step, self.last_step
        out.held_min_speed_mps = self.held_min_speed_mps
        out.ids = tuple(i for i, k in zip(self.ids, keep, strict=True) if k)
        out.sources = tuple(s for s, k in zip(self.sources, keep, strict=True) if k)
        for name in ("s", "v", "llo", "lhi", "ylo", "yhi", "valid_from", "held"):
            setattr(out, name, getattr(self, name)[keep])
        out._v_max = None
        out._init_derived(None)
        return out

    def _row_only(self, at: int) -> Traffic:
        """Only row `at` (`subset` of one row, as views: traffic arrays are never written after they are made)."""
        out = object.__new__(Traffic)
        out.first_step, out.last_step = self.first_step, self.last_step
        out.held_min_speed_mps = self.held_min_speed_mps
        out.ids, out.sources = self.ids[at : at + 1], self.sources[at : at + 1]
        for name in ("s", "v", "llo", "lhi", "ylo", "yhi", "valid_from", "held"):
            setattr(out, name, getattr(self, name)[at : at + 1])
        out._v_max = None
        out._init_derived(None)
        return out

    def near(self, s_lo_m: float, s_hi_m: float) -> Traffic:
        """Vehicles whose s range over the window comes within [s_lo, s_hi] (s is monotone: speeds >= 0)."""
        if len(self) == 0:
            return self
        # s is non-decreasing along a row: its range is [first column, last column]
        keep = (self.s[:, -1] >= s_lo_m) & (self.s[:, 0] <= s_hi_m)
        return self if keep.all() else self.subset(keep)

    def _cols(self, own: Occupancy) -> tuple[slice, slice] | None:
        lo = max(own.start_step, self.first_step)
        hi = min(own.end_step, self.last_step)
        if hi < lo:
            return None
        return slice(lo - own.start_step, hi - own.start_step + 1), slice(
            lo - self.first_step, hi - self.first_step + 1
        )

    def conflicting(self, own: Occupancy, rules: SafetyRules) -> tuple[tuple[str, ...], int | None]:
        """Ids of the vehicles `own` conflicts with (the rules of `conflicts`, without the details), and
        the index into `own` of the earliest conflicting sample (None without conflicts)."""
        found = self._hits(own, rules)
        if found is None:
            return (), None
        hits, oc, rows_of = found[0], found[1], found[-1]
        by_row = hits.any(axis=1)
        rows = np.flatnonzero(by_row)
        if rows.size == 0:
            return (), None
        first = int(np.argmax(hits[rows].any(axis=0)))
        ids = self.ids
        return tuple(ids[rows_of[i]] for i in rows), oc.start + first

    def conflicting_batch(self, batch: OccupancyBatch, rules: SafetyRules) -> list[tuple[tuple[str, ...], int | None]]:
        """`conflicting` for every row of `batch`: the compiled kernel, the same answers as the numpy reference.

        `conflicting_batch_reference` is the definition (tests compare the two on random inputs); the kernel
        walks each (plan, vehicle) pair's columns once and stops at its first conflict.
        """
        count = len(batch)
        if len(self) == 0:
            return [((), None)] * count
        first_hits = self._first_hits(batch, rules)
        ids = self.ids
        out: list[tuple[tuple[str, ...], int | None]] = [((), None)] * count
        pc, pr = np.nonzero(first_hits >= 0)  # plan-major, vehicles in row order
        for c, r, j in zip(pc.tolist(), pr.tolist(), first_hits[pc, pr].tolist(), strict=True):
            found, earliest = out[c]
            out[c] = ((*found, ids[r]), j if earliest is None else min(earliest, j))
        return out

    def _first_hits(self, batch: OccupancyBatch, rules: SafetyRules) -> np.ndarray:
        """First conflicting column of every (plan of `batch`, vehicle row) pair, -1 where none.

        A pair's answer depends on the plan and that one vehicle's row alone (the reach the kernel is given
        only skips samples where no rule can bite, and each call's reach covers its own pairs). So for a
        traffic made by `with_row`, the answers against the traffic it was made of (kept per batch, for the
        next yield's traffic) are reused and only the changed row's column is worked out.
        """
        changed = self._changed
        if changed is None or len(changed[0]) == 0:
            return self._kernel_hits(batch, rules)
        base, at, how = changed
        entry = base._batch_hits.get(id(batch))
        if entry is None or entry[0] is not batch or entry[1] != rules:
            entry = base._batch_hits[id(batch)] = (batch, rules, base._kernel_hits(batch, rules))
        hits = entry[2]
        if how == "delete":
            return np.delete(hits, at, axis=1)
        column = self._row_only(at)._kernel_hits(batch, rules)[:, 0]
        if how == "insert":
            return np.insert(hits, at, column, axis=1)
        out = hits.copy()
        out[:, at] = column
        return out

    def _kernel_hits(self, batch: OccupancyBatch, rules: SafetyRules) -> np.ndarray:
        """`_first_hits` by the compiled kernel, every pair."""
        reach = rules.vehicle_length_m + rules.min_headway_s * max(self.v_max, float(batch.speed_mps.max()))
        reach += rules.margin_m
        b_lo, b_hi, b_ylo, b_yhi = batch.base
        c = np.ascontiguousarray
        first_hits = pair_first_hits(
            c(batch.s_m, dtype=np.float64), c(batch.speed_mps, dtype=np.float64),
            c(batch.lane_lo, dtype=np.int64), c(batch.lane_hi, dtype=np.int64),
            c(batch.y_lo_m, dtype=np.float64), c(batch.y_hi_m, dtype=np.float64),
            c(batch.lengths, dtype=np.int64), int(b_lo), int(b_hi), float(b_ylo), float(b_yhi),
            c(self.s, dtype=np.float64), c(self.v, dtype=np.float64),
            c(self.llo, dtype=np.int64), c(self.lhi, dtype=np.int64),
            c(self.ylo, dtype=np.float64), c(self.yhi, dtype=np.float64),
            c(self.valid_from, dtype=np.int64), c(self.held, dtype=np.int64), min(batch.s_m.shape[1], self.s.shape[1]),
            float(rules.d_safe_m), float(rules.min_headway_s), float(rules.vehicle_length_m), float(rules.margin_m),
            float(max(reach, rules.d_safe_m + rules.margin_m)), _GRACE_EPS_M, self.held_min_speed_mps,
        )  # fmt: skip
        return first_hits

    def conflicting_batch_reference(
        self, batch: OccupancyBatch, rules: SafetyRules
    ) -> list[tuple[tuple[str, ...], int | None]]:
        """`conflicting` for every row of `batch`, in one pass over (close pairs x steps) arrays.

        The same elementwise rules as `_hits`, so the same answers. `_hits` drops the rows that never come
        within reach only to save work (such a row cannot break a rule), so this keeps every (plan, vehicle)
        pair that comes within the largest reach of any plan in the batch. The batch must start at this
        window's first step and its numbers must be finite (see `batchable`).
        """
        count = len(batch)
        none: list[tuple[tuple[str, ...], int | None]] = [((), None)] * count
        if len(self) == 0:
            return none
        width = min(batch.s_m.shape[1], self.s.shape[1])
        cols = _ARANGE[:width] if width <= _ARANGE.shape[0] else np.arange(width)
        valid = cols[None, :] < np.minimum(batch.lengths, self.s.shape[1])[:, None]
        # padding columns get s = NaN: no comparison with NaN passes, so they never conflict
        s_own = np.where(valid, batch.s_m[:, :width], np.nan)
        # (padding speeds are 0 <= any real one: the largest reach of the batch, at least each plan's own)
        reach = rules.vehicle_length_m + rules.min_headway_s * max(self.v_max, float(batch.speed_mps.max()))
        reach += rules.margin_m
        # Pairs that can come within reach, from each one's s range over blocks of columns: within a block
        # |s_b - s_a| >= max(min s_b - max s_a, min s_a - max s_b) (rounding is monotone), so a pair whose
        # bound stays beyond reach in every block cannot break a rule there. (The finite padding of
        # `batch.s_m` only widens the last blocks' ranges: more pairs, each checked exactly below.)
        starts = cols[::_BLOCK]
        s_pad = batch.s_m[:, :width]
        own_lo, own_hi = np.minimum.reduceat(s_pad, starts, axis=1), np.maximum.reduceat(s_pad, starts, axis=1)
        s_b = self.s[:, :width]
        b_lo, b_hi = np.minimum.reduceat(s_b, starts, axis=1), np.maximum.reduceat(s_b, starts, axis=1)
        gap_lb = np.maximum(b_lo[None, :, :] - own_hi[:, None, :], own_lo[:, None, :] - b_hi[None, :, :])
        close = (gap_lb < max(reach, rules.d_safe_m + rules.margin_m)).any(axis=2)
        close |= self.held[None, :].astype(bool)  # a held row is taken behind the plan: always checked
        pc, pr = np.nonzero(close)  # (plan, vehicle) pairs, plan-major, vehicles in row order
        if pc.size == 0:
            return none
        # Pairs are independent: checked in chunks that keep every temporary array small (allocations
        # past malloc's mmap threshold cost page faults every time, more than the arithmetic).
        chunk = max(1, _CHUNK_ELEMENTS // width)
        out = list(none)
        ids = self.ids
        bound = max(reach, rules.d_safe_m + rules.margin_m)
        for lo in range(0, pc.size, chunk):
            c_idx, r_idx = pc[lo : lo + chunk], pr[lo : lo + chunk]
            for c, r, j in self._sparse_pair_hits(batch, s_own, c_idx, r_idx, cols, rules, bound):
                found, earliest = out[c]
                out[c] = ((*found, ids[r]), j if earliest is None else min(earliest, j))
        return out

    def _sparse_pair_hits(
        self,
        batch: OccupancyBatch,
        s_own: np.ndarray,
        pc: np.ndarray,
        pr: np.ndarray,
        cols: np.ndarray,
        rules: SafetyRules,
        bound_m: float,
    ) -> list[tuple[int, int, int]]:
        """(plan, vehicle row, first conflicting column) of the pairs that conflict, as `_hits` finds them.

        The rules are evaluated only at the samples where a pair is within `bound_m` (nowhere else can one
        be broken), as flat lists of (pair, column) samples; the grace for pairs already too close at
        their first column is worked out on those same samples.
        """
        width = cols.shape[0]
        stride_a, stride_b = batch.s_m.shape[1], self.s.shape[1]
        eucl_req = rules.d_safe_m + rules.margin_m
        has_late = bool(self.valid_from.any())
        first = np.minimum(self.valid_from[pr], width - 1) if has_late else np.zeros(pc.size, dtype=np.int64)
        s_b = self.s[:, :width].take(pr, axis=0)
        held = np.flatnonzero(self.held[pr])
        if held.size:
            hp, hr = pc[held], pr[held]
            ylo_h, yhi_h = self.ylo[hr, :width], self.yhi[hr, :width]
            ylo_o, yhi_o = batch.y_lo_m[hp, :width], batch.y_hi_m[hp, :width]
            dy_h = np.maximum(0.0, np.maximum(ylo_h - yhi_o, ylo_o - yhi_h))
            s_b[held] = held_s(s_b[held], dy_h, s_own[hp], batch.speed_mps[hp, :width], eucl_req,
                               self.held_min_speed_mps)
        dx = (s_b - s_own.take(pc, axis=0)).ravel()
        adx = np.abs(dx)
        e = np.flatnonzero(adx < bound_m)  # samples within reach, in (pair, column) order
        if e.size == 0:
            return []
        pe, ce = np.divmod(e, width)
        ia = pc[pe] * stride_a + ce
        ib = pr[pe] * stride_b + ce
        dx_e, adx_e = dx[e], adx[e]
        llo_a, lhi_a = batch.lane_lo.ravel().take(ia), batch.lane_hi.ravel().take(ia)
        llo_b, lhi_b = self.llo.ravel().take(ib), self.lhi.ravel().take(ib)
        ylo_a, yhi_a = batch.y_lo_m.ravel().take(ia), batch.y_hi_m.ravel().take(ia)
        ylo_b, yhi_b = self.ylo.ravel().take(ib), self.yhi.ravel().take(ib)
        shared = (llo_a <= lhi_b) & (llo_b <= lhi_a)
        follower_v = np.where(dx_e > 0, batch.speed_mps.ravel().take(ia), self.v.ravel().take(ib))
        headway_req = rules.vehicle_length_m + rules.min_headway_s * follower_v + rules.margin_m
        lane_req = np.maximum(headway_req, rules.d_safe_m)
        dy = np.maximum(0.0, np.maximum(ylo_b - yhi_a, ylo_a - yhi_b))
        # hypot only where the Euclidean rule can bite (libm's hypot is slow; hypot >= |ds| elsewhere)
        dist = adx_e.copy()
        near = adx_e < eucl_req
        dist[near] = np.hypot(adx_e[near], dy[near])
        viol = (shared & (adx_e < lane_req)) | (dist < eucl_req)
        if has_late:
            viol &= ce >= self.valid_from[pr[pe]]
        if not viol.any():
            return []
        hits = viol
        # Grace (see `_hits`): a pair violating at its first column where the vehicles already are (own in
        # its lane before the plan acts) may stay in that violation, no worse, for the initial run.
        at_first = np.flatnonzero((ce == first[pe]) & viol)
        if at_first.size:
            p0 = pe[at_first]
            b_lo, b_hi, b_ylo, b_yhi = batch.base
            shared0 = (b_lo <= lhi_b[at_first]) & (llo_b[at_first] <= b_hi)
            adx0, req0 = adx_e[at_first], lane_req[at_first]
            dy0 = np.maximum(0.0, np.maximum(ylo_b[at_first] - b_yhi, b_ylo - yhi_b[at_first]))
            sev0 = np.maximum(np.where(shared0, req0 - adx0, -np.inf), eucl_req - np.hypot(adx0, dy0))
            keep = sev0 > 0
            if keep.any():
                graced_pairs, sev0 = p0[keep], sev0[keep]
                slot = np.full(pc.size, -1, dtype=np.int64)
                slot[graced_pairs] = np.arange(graced_pairs.size)
                mine = np.flatnonzero(slot[pe] >= 0)  # samples of graced pairs
                dense = np.zeros((graced_pairs.size, width), dtype=bool)
                dense[slot[pe[mine]], ce[mine]] = viol[mine]
                run_end = _first_false_after(dense, first[graced_pairs])
                g = slot[pe[mine]]
                severity = np.maximum(
                    np.where(shared[mine], lane_req[mine] - adx_e[mine], -np.inf), eucl_req - dist[mine]
                )
                tolerated = (
                    (ce[mine] >= first[graced_pairs][g])
                    & (ce[mine] < run_end[g])
                    & (severity <= sev0[g] + _GRACE_EPS_M)
                )
                hits = viol.copy()
                hits[mine[tolerated]] = False
        hit_p, at = np.unique(pe[hits], return_index=True)  # the first sample of a pair is its earliest
        if hit_p.size == 0:
            return []
        return list(zip(pc[hit_p].tolist(), pr[hit_p].tolist(), ce[hits][at].tolist(), strict=True))

    def conflicts(self, own: Occupancy, rules: SafetyRules, first_only: bool = False) -> list[Conflict]:
        """The first conflicting sample with every vehicle that has one, in vehicle order."""
        found = self._hits(own, rules)
        if found is None:
            return []
        hits, oc, tc, adx, dist, shared, lane_req, headway_req, eucl_req, rows_of = found
        llo_a = own.lane_lo[oc]
        out: list[Conflict] = []
        for i in np.flatnonzero(hits.any(axis=1)):
            j = int(np.argmax(hits[i]))
            row = int(rows_of[i])
            lane_hit = bool(shared[i, j]) and adx[i, j] < lane_req[i, j]
            if lane_hit and adx[i, j] < rules.d_safe_m:
                rule, dist_m, req = "same_lane", float(adx[i, j]), rules.d_safe_m
            elif lane_hit:
                rule, dist_m, req = "headway", float(adx[i, j]), float(headway_req[i, j])
            else:
                rule, dist_m, req = "euclidean", float(dist[i, j]), eucl_req
            lane = int(max(llo_a[j], self.llo[row, tc][j])) if shared[i, j] else None
            out.append(
                Conflict(
                    vehicle_id=self.ids[row],
                    source=self.sources[row],
                    rule=rule,
                    t_s=(own.start_step + oc.start + j) * own.dt_s,
                    lane=lane,
                    distance_m=dist_m,
                    required_m=req,
                )
            )
            if first_only:
                break
        return out

    def _hits(self, own: Occupancy, rules: SafetyRules):
        """Conflicting samples of `own` with the rows that come within reach; the last item holds those rows."""
        if len(self) == 0:
            return None
        cols = self._cols(own)
        if cols is None:
            return None
        oc, tc = cols
        s_a, v_a = own.s_m[oc], own.speed_mps[oc]
        llo_a, lhi_a, ylo_a, yhi_a = own.lane_lo[oc], own.lane_hi[oc], own.y_lo_m[oc], own.y_hi_m[oc]
        s_b = self.s[:, tc]
        if self.held.any():
            h = np.flatnonzero(self.held)
            dy_h = np.maximum(0.0, np.maximum(self.ylo[h, tc] - yhi_a, ylo_a - self.yhi[h, tc]))
            s_b = s_b.copy()
            s_b[h] = held_s(s_b[h], dy_h, s_a, v_a, rules.d_safe_m + rules.margin_m, self.held_min_speed_mps)
        dx = s_b - s_a
        adx = np.abs(dx)
        # Only vehicles that ever come within the largest distance at which any rule can bite are checked.
        reach = rules.vehicle_length_m + rules.min_headway_s * max(self.v_max, float(v_a.max())) + rules.margin_m
        close = (adx < max(reach, rules.d_safe_m + rules.margin_m)).any(axis=1)
        rows_of = np.flatnonzero(close)
        if rows_of.size == 0:
            return None
        if rows_of.size < close.shape[0]:
            dx, adx = dx[rows_of], adx[rows_of]
        # rows x window, copied once (a row index array with a column slice)
        v_b = self.v[rows_of, tc]
        llo_b, lhi_b = self.llo[rows_of, tc], self.lhi[rows_of, tc]
        ylo_b, yhi_b = self.ylo[rows_of, tc], self.yhi[rows_of, tc]
        valid_from = self.valid_from[rows_of]
        shared = (llo_a <= lhi_b) & (llo_b <= lhi_a)
        follower_v = np.where(dx > 0, v_a, v_b)
        headway_req = rules.vehicle_length_m + rules.min_headway_s * follower_v + rules.margin_m
        dy = np.maximum(0.0, np.maximum(ylo_b - yhi_a, ylo_a - yhi_b))
        dist = np.hypot(adx, dy)
        eucl_req = rules.d_safe_m + rules.margin_m
        # same lane |ds| < d_safe (the paper's rule) is part of the headway rule when length >= d_safe
        lane_req = np.maximum(headway_req, rules.d_safe_m)
        viol = (shared & (adx < lane_req)) | (dist < eucl_req)
        if tc.start > 0 or valid_from.any():  # rows that start inside the window: no conflict before they exist
            exists = np.arange(viol.shape[1])[None, :] + tc.start >= valid_from[:, None]
            viol &= exists
            first = np.argmax(exists, axis=1)
        else:
            first = np.zeros(viol.shape[0], dtype=np.int64)
        if not viol.any():
            return None
        rows = np.arange(rows_of.size)
        hits = viol
        # Grace for pairs already too close where the vehicles are now (own in its lane before the plan
        # acts): the initial run of violating samples is tolerated while it is no worse than at the start.
        # The plan's first sample is at least as wide as that configuration, so no violation there means
        # no pre-existing one.
        if viol[rows, first].any():
            severity = np.maximum(np.where(shared, lane_req - adx, -np.inf), eucl_req - dist)
            sev0 = severity[rows, first]
            if own.base is not None and oc.start == 0:
                b_lo, b_hi, b_ylo, b_yhi = own.base
                f_llo, f_lhi = llo_b[rows, first], lhi_b[rows, first]
                f_ylo, f_yhi = ylo_b[rows, first], yhi_b[rows, first]
                shared0 = (b_lo <= f_lhi) & (f_llo <= b_hi)
                adx0, req0 = adx[rows, first], lane_req[rows, first]
                dy0 = np.maximum(0.0, np.maximum(f_ylo - b_yhi, b_ylo - f_yhi))
                sev0 = np.maximum(np.where(shared0, req0 - adx0, -np.inf), eucl_req - np.hypot(adx0, dy0))
            start_viol = sev0 > 0
            if start_viol.any():
                run_end = np.where(start_viol, _first_false_after(viol, first), first)
                idx = np.arange(viol.shape[1])[None, :]
                within = (idx >= first[:, None]) & (idx < run_end[:, None])
                tolerated = within & start_viol[:, None] & (severity <= sev0[:, None] + _GRACE_EPS_M)
                hits = viol & ~tolerated
        return hits, oc, tc, adx, dist, shared, lane_req, headway_req, eucl_req, rows_of

    def min_distance(self, own: Occupancy) -> np.ndarray:
        """Closest Euclidean centre distance to any other vehicle at each of own's samples (inf where none)."""
        out = np.full(len(own), np.inf)
        if len(self) == 0:
            return out
        cols = self._cols(own)
        if cols is None:
            return out
        oc, tc = cols
        dx = np.abs(self.s[:, tc] - own.s_m[oc])
        dy = np.maximum(0.0, np.maximum(self.ylo[:, tc] - own.y_hi_m[oc], own.y_lo_m[oc] - self.yhi[:, tc]))
        out[oc] = np.hypot(dx, dy).min(axis=0)
        return out


def _row(occupancy: Occupancy, first_step: int, last_step: int) -> tuple:
    """One vehicle's row over [first_step, last_step]: s, v, lane_lo, lane_hi, y_lo, y_hi and its first valid
    column, as `Traffic.__init__` fills a row (before the prediction exists, its first sample repeated)."""
    occ = occupancy.window(first_step, last_step)
    off = max(0, occ.start_step - first_step)
    t = last_step - first_step + 1
    out = []
    for source, dtype in ((occ.s_m, float), (occ.speed_mps, float), (occ.lane_lo, np.int64), (occ.lane_hi, np.int64),
                          (occ.y_lo_m, float), (occ.y_hi_m, float)):
        row = np.empty(t, dtype=dtype)
        row[off : off + len(occ)] = source
        row[:off] = source[0]
        out.append(row)
    return (*out, off)


def _first_false_after(viol: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Per row, the first column >= first[row] where viol is False (the row length if none)."""
    n, t = viol.shape
    idx = np.arange(t)[None, :]
    false_after = (~viol) & (idx >= first[:, None])
    has = false_after.any(axis=1)
    return np.where(has, np.argmax(false_after, axis=1), t)
