"""Time-indexed occupancy Omega(t') = (lanes, s, y) of a plan or of a vehicle's current state (paper §V-B)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from mindcavs_proto import (
    BSM,
    LANE_CHANGE_S,
    MAX_ACCEL_MPS2,
    Plan,
    lane_change_x_loss_m,
    lane_change_x_loss_scale_m2ps,
)

from .kernels import occupancy_rows

ACCEL_LIMIT_MPS2 = MAX_ACCEL_MPS2  # [m/s^2] the world's bound on |acceleration| (mindcavs_proto.dynamics)
# [s] time constant of the world's speed controller: highway-env's ControlledVehicle.TAU_ACC (acceleration =
# (target - speed) / TAU, clipped at ACCEL_LIMIT_MPS2). Not in proto yet; see docs/arbitration.md.
SPEED_TAU_S = 0.6
SUBSTEPS = 2  # the world integrates at 20 Hz under the 10 Hz lockstep (forward Euler, targets fixed per step; the
# compiled occupancy kernel assumes 2)
LANE_WIDTH_M = 4.0  # [m] default; plans use the road's lane width
# A lane change makes the path longer than the x progress: the vehicle ends up
# mindcavs_proto.lane_change_x_loss_m behind a straight-driving model (measured in the world), most of it within
# ~1 s (time constant 0.3 s). The model subtracts that (tests/integration/mec_arbiter/test_arbiter_with_world.py).
LANE_CHANGE_X_LOSS_TAU_S = 0.3
_EPS = 1e-9


def steps(duration_s: float, dt_s: float) -> int:
    """Whole steps in `duration_s` (the epsilon keeps 0.30000000000000004 / 0.1 from becoming 4)."""
    return int(round(duration_s / dt_s + _EPS))


@dataclass(frozen=True)
class Dynamics:
    """What the occupancy model assumes the executing vehicle does (the world's controller, see module doc)."""

    accel_limit_mps2: float = ACCEL_LIMIT_MPS2
    speed_tau_s: float = SPEED_TAU_S
    lane_change_s: float = LANE_CHANGE_S
    lane_width_m: float = LANE_WIDTH_M


DEFAULT_DYNAMICS = Dynamics()


@dataclass(frozen=True)
class OccupancySample:
    """One sample: at sim time `t_s` the vehicle's centre is at `s_m`, laterally within [y_lo, y_hi], in `lanes`."""

    t_s: float
    lanes: frozenset[int]
    s_m: float
    y_lo_m: float
    y_hi_m: float


@dataclass(frozen=True, eq=False)
class Occupancy:
    """Samples at `dt_s` from step `start_step` on; lanes are a contiguous interval [lane_lo, lane_hi].

    `y_lo_m`/`y_hi_m` bound the lateral position of the vehicle's centre: a lane centre when it is in a
    lane, the whole span between the two lane centres while it changes lanes (the world's controller
    moves most of the way within 0.4-1.8 s, so any single modelled position would be optimistic for one
    of the two lanes). Arrays have one entry per step, so conflict checks are vectorised. Time is
    absolute sim time on the step grid, so occupancies of different plans align exactly.
    """

    start_step: int
    dt_s: float
    s_m: np.ndarray
    speed_mps: np.ndarray
    lane_lo: np.ndarray
    lane_hi: np.ndarray
    y_lo_m: np.ndarray
    y_hi_m: np.ndarray
    # (lane_lo, lane_hi, y_lo, y_hi) where the vehicle is before the plan acts (its lane at the start): a
    # pair already too close there is a pre-existing situation, one made too close by the plan is not.
    base: tuple[int, int, float, float] | None = None

    def __len__(self) -> int:
        return int(self.s_m.shape[0])

    @property
    def end_step(self) -> int:
        """Step of the last sample (inclusive)."""
        return self.start_step + len(self) - 1

    @property
    def start_time_s(self) -> float:
        return self.start_step * self.dt_s

    def t_s(self, index: int) -> float:
        """Sim time of sample `index`."""
        return (self.start_step + index) * self.dt_s

    def lanes_at(self, index: int) -> frozenset[int]:
        return frozenset(range(int(self.lane_lo[index]), int(self.lane_hi[index]) + 1))

    def index_of(self, step: int) -> int:
        """Index of `step` clamped into this occupancy."""
        return min(max(step - self.start_step, 0), len(self) - 1)

    @property
    def samples(self) -> tuple[OccupancySample, ...]:
        return tuple(
            OccupancySample(
                t_s=self.t_s(i),
                lanes=self.lanes_at(i),
                s_m=float(self.s_m[i]),
                y_lo_m=float(self.y_lo_m[i]),
                y_hi_m=float(self.y_hi_m[i]),
            )
            for i in range(len(self))
        )

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.s_m, self.speed_mps, self.lane_lo, self.lane_hi, self.y_lo_m, self.y_hi_m)

    def window(self, first_step: int, last_step: int) -> Occupancy:
        """Samples of steps [first_step, last_step]: cut, and extended at constant final speed and lanes."""
        extended = self.extended_to(last_step)
        lo = max(0, first_step - extended.start_step)
        hi = last_step - extended.start_step + 1
        if lo == 0 and hi >= len(extended):
            return extended
        s, v, llo, lhi, ylo, yhi = (a[lo:hi] for a in extended._arrays())
        base = self.base if lo == 0 else None
        return Occupancy(extended.start_step + lo, self.dt_s, s, v, llo, lhi, ylo, yhi, base)

    def extended_to(self, end_step: int) -> Occupancy:
        """Continue at the final speed in the final lanes up to `end_step` (what a vehicle does after its plan)."""
        extra = end_step - self.end_step
        if extra <= 0:
            return self
        k = np.arange(1, extra + 1)
        v = float(self.speed_mps[-1])
        return Occupancy(
            start_step=self.start_step,
            dt_s=self.dt_s,
            s_m=np.concatenate([self.s_m, self.s_m[-1] + v * self.dt_s * k]),
            speed_mps=np.concatenate([self.speed_mps, np.full(extra, v)]),
            lane_lo=np.concatenate([self.lane_lo, np.full(extra, self.lane_lo[-1])]),
            lane_hi=np.concatenate([self.lane_hi, np.full(extra, self.lane_hi[-1])]),
            y_lo_m=np.concatenate([self.y_lo_m, np.full(extra, self.y_lo_m[-1])]),
            y_hi_m=np.concatenate([self.y_hi_m, np.full(extra, self.y_hi_m[-1])]),
            base=self.base,
        )

    def followed_by(self, later: Occupancy) -> Occupancy:
        """This occupancy up to `later.start_step`, then `later` (e.g. current state until a plan starts)."""
        keep = max(0, min(len(self), later.start_step - self.start_step))
        if keep == 0:
            return later
        return Occupancy(
            self.start_step,
            self.dt_s,
            *(
                np.concatenate([mine[:keep], theirs])
                for mine, theirs in zip(self._arrays(), later._arrays(), strict=True)
            ),
        )

    def shifted_from(self, step: int, ds_m: float) -> Occupancy:
        """The same occupancy with `ds_m` added to s from `step` on (re-anchoring a plan on a fresh BSM)."""
        if ds_m == 0.0:
            return self
        s = self.s_m.copy()
        s[max(0, step - self.start_step) :] += ds_m
        return Occupancy(self.start_step, self.dt_s, s, *self._arrays()[1:], base=self.base)


def _lane_y(lane: np.ndarray | int, lane_width_m: float) -> np.ndarray | float:
    return (lane - 1) * lane_width_m


_POWERS: dict[float, np.ndarray] = {}  # r -> r ** [0, 1, 2, ...]: the geometric approach's factors
_ARANGE = np.arange(0, 1 << 13)  # 0, 1, 2, ... as int64 (what np.arange(1, k + 1) would give, sliced)


def _powers(r: float, n: int) -> np.ndarray:
    """r ** [0 .. n] (elementwise, bit for bit what `r ** np.arange(...)` gives), cached per r."""
    table = _POWERS.get(r)
    if table is None or table.shape[0] <= n:
        size = max(1 << 13, 1 << (n + 1).bit_length())
        table = r ** np.arange(0, size)
        _POWERS[r] = table
    return table


def _arange(n: int) -> np.ndarray:
    """0 .. n - 1 (a view of a shared table; the same values as np.arange(n))."""
    return _ARANGE[:n] if n <= _ARANGE.shape[0] else np.arange(n)


_LOSS_SHAPES: dict[float, np.ndarray] = {}  # dt -> 1 - exp(-k dt / tau), k = 0, 1, ...: the lane change's x loss


def _loss_shape(dt_s: float, n: int) -> np.ndarray:
    """1 - exp(-k * dt / tau) for k in [0, n) (bit for bit what computing it on np.arange(n) gives), cached per dt."""
    table = _LOSS_SHAPES.get(dt_s)
    if table is None or table.shape[0] < n:
        size = max(1 << 13, 1 << n.bit_length())
        table = 1.0 - np.exp(-np.arange(size) * dt_s / LANE_CHANGE_X_LOSS_TAU_S)
        _LOSS_SHAPES[dt_s] = table
    return table[:n]


def speed_profile(v0: float, targets: list[tuple[float, int]], dt_s: float, dynamics: Dynamics) -> np.ndarray:
    """Speeds and distances at every step boundary: shape (2, 1 + total steps), row 0 speed, row 1 distance.

    `targets` is a list of (target speed, number of steps). The world tracks the target with
    a = clip((target - v) / tau, +-accel_limit), integrated by forward Euler at SUBSTEPS per step
    (position first, with the speed before the update). This is computed in closed form per segment:
    a constant-acceleration phase while the demanded acceleration is clipped, then the geometric
    approach of the linear controller.
    """
    h = dt_s / SUBSTEPS
    tau, a_max = dynamics.speed_tau_s, dynamics.accel_limit_mps2
    r = 1.0 - h / tau
    merged: list[list[float]] = []
    for target, n in targets:
        if n <= 0:
            continue
        if merged and abs(merged[-1][0] - target) < _EPS:
            merged[-1][1] += n
        else:
            merged.append([target, n])
    total_sub = SUBSTEPS * sum(int(n) for _, n in merged)
    powers = _powers(r, total_sub)
    v_sub = np.empty(total_sub + 1)
    v_sub[0] = v0
    j0 = 0
    v = v0
    band = a_max * tau
    for target, n in merged:
        m = SUBSTEPS * int(n)
        gap = target - v
        out = v_sub[j0 + 1 : j0 + m + 1]
        if abs(gap) < 1e-12:
            out[:] = v
        elif abs(gap) > band + _EPS:
            clipped = min(m, math.ceil((abs(gap) - band) / (a_max * h) - _EPS))
            step = math.copysign(a_max * h, gap)
            out[:clipped] = v + step * _arange(clipped + 1)[1:]
            v_c = v + step * clipped
            out[clipped:] = target - (target - v_c) * powers[1 : m - clipped + 1]
        else:
            out[:] = target - gap * powers[1 : m + 1]
        j0 += m
        v = float(out[-1])
    speeds = v_sub[::SUBSTEPS]
    # distance at each step boundary: h * (sum of the substep speeds before it)
    csum = np.cumsum(v_sub[:-1]) * h
    dist = np.empty(speeds.shape[0])
    dist[0] = 0.0
    dist[1:] = csum[SUBSTEPS - 1 :: SUBSTEPS]
    return np.vstack([speeds, dist])


def plan_occupancy(
    plan: Plan,
    start_x_m: float,
    start_lane: int,
    start_speed_mps: float,
    start_time_s: float,
    dt_s: float,
    dynamics: Dynamics = DEFAULT_DYNAMICS,
) -> Occupancy:
    """Occupancy of `plan` executed from the given state at `start_time_s`.

    Primitives run in order for their `hold_s` (rounded cumulatively to the step grid, as the vehicle's
    executor does); the world's speed controller tracks each primitive's `speed_mps` (see
    `speed_profile`). A primitive whose `target_lane` differs from the lane the vehicle is heading to
    starts a lane change that occupies both lanes (every lane in between, for a malformed jump) for
    `dynamics.lane_change_s`, with the centre anywhere between the two lane centres, then the new lane.
    Lane changes are sequential: one that is asked for while another is still running starts when that
    one ends. The occupancy covers the plan's duration, or longer when the last lane change ends after it.
    """
    start_step = steps(start_time_s, dt_s)
    primitives = plan.primitives
    # cumulative holds summed in order (what np.cumsum does), rounded to whole steps
    bounds: list[int] = []
    total_s = 0.0
    for p in primitives:
        total_s += p.hold_s
        bounds.append(int(round(total_s / dt_s + _EPS)))
    change_steps = max(1, steps(dynamics.lane_change_s, dt_s))

    changes: list[tuple[int, int, int, int]] = []  # (first step, end step exclusive, from lane, to lane)
    heading_lane = start_lane
    free_at = 0
    first = 0
    for primitive, bound in zip(primitives, bounds, strict=True):
        if primitive.target_lane != heading_lane:
            begin = max(first, free_at)
            changes.append((begin, begin + change_steps, heading_lane, primitive.target_lane))
            heading_lane = primitive.target_lane
            free_at = begin + change_steps
        first = bound
    n_steps = max(bounds[-1], free_at)

    lane_lo = np.full(n_steps + 1, start_lane, dtype=np.int64)
    if changes:
        lane_hi = lane_lo.copy()
        for begin, end, from_lane, to_lane in changes:
            lane_lo[begin:end] = min(from_lane, to_lane)
            lane_hi[begin:end] = max(from_lane, to_lane)
            lane_lo[end:] = to_lane
            lane_hi[end:] = to_lane
    else:
        lane_hi = lane_lo  # never written: one array serves both

    segments = []
    prev = 0
    for primitive, bound in zip(primitives, bounds, strict=True):
        segments.append((primitive.speed_mps, bound - prev))
        prev = bound
    if n_steps > bounds[-1]:  # the last target also holds while a late lane change finishes
        segments.append((primitives[-1].speed_mps, n_steps - bounds[-1]))
    profile = speed_profile(start_speed_mps, segments, dt_s, dynamics)
    w = dynamics.lane_width_m
    y0 = (start_lane - 1) * w
    s_m = start_x_m + profile[1]
    if changes:
        for begin, _end, from_lane, to_lane in changes:
            loss_m = lane_change_x_loss_m(float(profile[0][begin]), w, abs(to_lane - from_lane))
            s_m[begin:] -= loss_m * _loss_shape(dt_s, n_steps + 1 - begin)
        y_lo = (lane_lo - 1) * w
        y_hi = (lane_hi - 1) * w
    else:
        y_lo = y_hi = np.full(n_steps + 1, y0)  # (lane - 1) * w, computed once
    return Occupancy(
        start_step=start_step,
        dt_s=dt_s,
        s_m=s_m,
        speed_mps=profile[0],
        lane_lo=lane_lo,
        lane_hi=lane_hi,
        y_lo_m=y_lo,
        y_hi_m=y_hi,
        base=(start_lane, start_lane, y0, y0),
    )


def state_occupancy(
    bsm: BSM, horizon_s: float, dt_s: float, lane_width_m: float = LANE_WIDTH_M, lanes_count: int | None = None
) -> Occupancy:
    """Constant speed from the BSM's time for `horizon_s` (vehicles without an active plan).

    Laterally the vehicle is where the BSM says; if that is off its lane's centre (it is changing lanes,
    or drifting) it is counted anywhere between there and that centre, and in every lane its body
    overlaps, for the whole prediction.
    """
    n = steps(horizon_s, dt_s)
    k = np.arange(n + 1)
    centre = _lane_y(bsm.lane, lane_width_m)
    y_lo, y_hi = min(bsm.y_m, centre), max(bsm.y_m, centre)
    half_lane, half_body = lane_width_m / 2, bsm.width_m / 2
    lo = max(1, math.floor((y_lo - half_body + half_lane) / lane_width_m + _EPS) + 1)
    hi = math.ceil((y_hi + half_body + half_lane) / lane_width_m - _EPS)
    lo, hi = min(lo, bsm.lane), max(hi, bsm.lane)
    if lanes_count is not None:
        hi = max(bsm.lane, min(hi, lanes_count + 1))
    return Occupancy(
        start_step=steps(bsm.sim_time_s, dt_s),
        dt_s=dt_s,
        s_m=bsm.x_m + bsm.speed_mps * dt_s * k,
        speed_mps=np.full(n + 1, bsm.speed_mps),
        lane_lo=np.full(n + 1, lo, dtype=np.int64),
        lane_hi=np.full(n + 1, hi, dtype=np.int64),
        y_lo_m=np.full(n + 1, y_lo),
        y_hi_m=np.full(n + 1, y_hi),
    )


@dataclass(frozen=True, eq=False)
class OccupancyBatch:
    """Occupancies of several plans from one start state as (plans x samples) arrays, padded to one length.

    Row i holds exactly (bit for bit) what `plan_occupancy` gives for plan i in its first `lengths[i]`
    columns; the rest of the row is padding that no check may read (`row` cuts it off).
    """

    start_step: int
    dt_s: float
    lengths: np.ndarray
    s_m: np.ndarray
    speed_mps: np.ndarray
    lane_lo: np.ndarray
    lane_hi: np.ndarray
    y_lo_m: np.ndarray
    y_hi_m: np.ndarray
    base: tuple[int, int, float, float]

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    def subset(self, keep: np.ndarray) -> OccupancyBatch:
        """Only the rows in `keep` (indices)."""
        return OccupancyBatch(
            self.start_step,
            self.dt_s,
            self.lengths[keep],
            self.s_m[keep],
            self.speed_mps[keep],
            self.lane_lo[keep],
            self.lane_hi[keep],
            self.y_lo_m[keep],
            self.y_hi_m[keep],
            self.base,
        )

    def row(self, i: int) -> Occupancy:
        """Plan i's occupancy (views into the batch arrays)."""
        n = int(self.lengths[i])
        return Occupancy(
            self.start_step,
            self.dt_s,
            self.s_m[i, :n],
            self.speed_mps[i, :n],
            self.lane_lo[i, :n],
            self.lane_hi[i, :n],
            self.y_lo_m[i, :n],
            self.y_hi_m[i, :n],
            self.base,
        )


_NO_TABLE = np.empty(0)  # the first pass reads no table


def plan_occupancy_batch(
    plans: list[tuple],
    start_x_m: float,
    start_lane: int,
    start_speed_mps: float,
    start_time_s: float,
    dt_s: float,
    dynamics: Dynamics = DEFAULT_DYNAMICS,
) -> OccupancyBatch:
    """`plan_occupancy` of every plan (a sequence of primitives each) from one start, in one set of arrays.

    The compiled kernel (`kernels.occupancy_rows`): the arithmetic of `plan_occupancy_batch_reference`
    element for element and in the same order, so every value (padding included) is bit-identical.
    """
    h = dt_s / SUBSTEPS
    tau, a_max = dynamics.speed_tau_s, dynamics.accel_limit_mps2
    r = 1.0 - h / tau
    change_steps = max(1, steps(dynamics.lane_change_s, dt_s))
    count = len(plans)
    sizes = [len(p) for p in plans]
    offsets = np.zeros(count + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    flat = [p for primitives in plans for p in primitives]
    lanes = np.fromiter((p.target_lane for p in flat), np.int64, len(flat))
    speeds_in = np.fromiter((p.speed_mps for p in flat), float, len(flat))
    holds = np.fromiter((p.hold_s for p in flat), float, len(flat))
    w = dynamics.lane_width_m
    scale = lane_change_x_loss_scale_m2ps(w)  # the kernel caps it at LANE_CHANGE_X_LOSS_MAX_M itself
    lengths = np.empty(count, dtype=np.int64)
    none_f, none_i = np.empty((0, 0)), np.empty((0, 0), dtype=np.int64)
    args = (offsets, lanes, speeds_in, holds, dt_s, int(start_lane), float(start_speed_mps), float(start_x_m),
            a_max * tau, a_max * h, h, change_steps, scale, _EPS)  # fmt: skip
    width = occupancy_rows(*args, _NO_TABLE, _NO_TABLE, lengths, none_f, none_f, none_i, none_i, 0)
    powers = _powers(r, SUBSTEPS * (width - 1) + 1)
    shape = np.ascontiguousarray(_loss_shape(dt_s, width))
    s_m, speeds = np.empty((count, width)), np.empty((count, width))
    lane_lo, lane_hi = np.empty((count, width), dtype=np.int64), np.empty((count, width), dtype=np.int64)
    if occupancy_rows(*args, powers, shape, lengths, s_m, speeds, lane_lo, lane_hi, 1) != width:
        raise AssertionError("occupancy kernel tables too short")  # _powers/_loss_shape grow to what is asked
    y0 = (start_lane - 1) * w
    return OccupancyBatch(
        start_step=steps(start_time_s, dt_s),
        dt_s=dt_s,
        lengths=lengths,
        s_m=s_m,
        speed_mps=speeds,
        lane_lo=lane_lo,
        lane_hi=lane_hi,
        y_lo_m=(lane_lo - 1) * w,
        y_hi_m=(lane_hi - 1) * w,
        base=(start_lane, start_lane, y0, y0),
    )


def plan_occupancy_batch_reference(
    plans: list[tuple],
    start_x_m: float,
    start_lane: int,
    start_speed_mps: float,
    start_time_s: float,
    dt_s: float,
    dynamics: Dynamics = DEFAULT_DYNAMICS,
) -> OccupancyBatch:
    """`plan_occupancy` of every plan (a sequence of primitives each) from one start, in one set of arrays.

    The same arithmetic as `plan_occupancy` and `speed_profile`, element for element and in the same order
    (the per-segment and per-lane-change scalars in Python exactly as there, the elementwise parts over all
    plans at once), so every value is bit-identical; a dozen numpy calls in all instead of dozens per plan.
    """
    h = dt_s / SUBSTEPS
    tau, a_max = dynamics.speed_tau_s, dynamics.accel_limit_mps2
    r = 1.0 - h / tau
    band = a_max * tau
    change_steps = max(1, steps(dynamics.lane_change_s, dt_s))
    count = len(plans)
    n_steps_of: list[int] = []
    changes_of: list[list[tuple[int, int, int, int]]] = []
    # speed segments of all plans, one row each: plan, first substep, substeps, start speed, target,
    # clipped substeps, ramp step, gap of the geometric phase, flat (the closed form's scalars)
    segments: list[tuple[int, int, int, float, float, int, float, float, bool]] = []
    acc_h = a_max * h
    for c, primitives in enumerate(plans):
        # bounds, lane changes and speed segments exactly as plan_occupancy makes them
        total_s = 0.0
        changes: list[tuple[int, int, int, int]] = []
        raw: list[tuple[float, int]] = []
        heading_lane = start_lane
        free_at = first = prev = bound = 0
        for p in primitives:
            total_s += p.hold_s
            bound = int(round(total_s / dt_s + _EPS))
            if p.target_lane != heading_lane:
                begin = max(first, free_at)
                changes.append((begin, begin + change_steps, heading_lane, p.target_lane))
                heading_lane = p.target_lane
                free_at = begin + change_steps
            first = bound
            raw.append((p.speed_mps, bound - prev))
            prev = bound
        n_steps = max(bound, free_at)
        if n_steps > bound:  # the last target also holds while a late lane change finishes
            raw.append((primitives[-1].speed_mps, n_steps - bound))
        n_steps_of.append(n_steps)
        changes_of.append(changes)
        # speed_profile's merging of equal targets, then its closed form per segment
        merged: list[list[float]] = []
        for target, n in raw:
            if n <= 0:
                continue
            if merged and abs(merged[-1][0] - target) < _EPS:
                merged[-1][1] += n
            else:
                merged.append([target, n])
        j0 = 0
        v = start_speed_mps
        for target, n in merged:
            m = SUBSTEPS * int(n)
            gap = target - v
            if abs(gap) < 1e-12:
                segments.append((c, j0, m, v, target, 0, 0.0, 0.0, True))
            elif abs(gap) > band + _EPS:
                clipped = min(m, math.ceil((abs(gap) - band) / acc_h - _EPS))
                step = math.copysign(acc_h, gap)
                v_c = v + step * clipped
                segments.append((c, j0, m, v, target, clipped, step, target - v_c, False))
                v = v_c if clipped == m else float(target - (target - v_c) * _powers(r, m)[m - clipped])
            else:
                segments.append((c, j0, m, v, target, 0, 0.0, gap, False))
                v = float(target - gap * _powers(r, m)[m])
            j0 += m
    width = max(n_steps_of) + 1  # samples of the longest plan
    sub_width = SUBSTEPS * (width - 1) + 1
    powers = _powers(r, sub_width)
    v_sub = np.zeros((count, sub_width))
    v_sub[:, 0] = start_speed_mps
    if segments:
        seg_plan, seg_j0, seg_m, seg_v, seg_target, seg_clipped, seg_step, seg_gap, seg_flat = zip(
            *segments, strict=True
        )
        m_arr = np.asarray(seg_m)
        g = np.repeat(np.arange(len(seg_m)), m_arr)  # segment of every substep
        starts = np.cumsum(m_arr) - m_arr
        k = _arange(g.shape[0] + 1)[1:] - np.repeat(starts, m_arr)  # 1 .. m within its segment
        clipped_g = np.asarray(seg_clipped)[g]
        v_g = np.asarray(seg_v)[g]
        geometric = np.asarray(seg_target)[g] - np.asarray(seg_gap)[g] * powers[np.maximum(k - clipped_g, 0)]
        ramp = v_g + np.asarray(seg_step)[g] * k
        values = np.where(np.asarray(seg_flat)[g], v_g, np.where(k <= clipped_g, ramp, geometric))
        flat_index = np.asarray(seg_plan)[g] * sub_width + np.asarray(seg_j0)[g] + k
        v_sub.ravel()[flat_index] = values
    speeds = np.ascontiguousarray(v_sub[:, ::SUBSTEPS])  # (flat-indexed by the batch check)
    csum = np.cumsum(v_sub[:, :-1], axis=1) * h
    dist = np.empty((count, width))
    dist[:, 0] = 0.0
    dist[:, 1:] = csum[:, SUBSTEPS - 1 :: SUBSTEPS]
    s_m = start_x_m + dist
    w = dynamics.lane_width_m
    t = _arange(width)
    n_changes = max(len(ch) for ch in changes_of)
    if n_changes:
        shape = _loss_shape(dt_s, width)
        begins = np.full((count, n_changes + 1), width, dtype=np.int64)  # `width`: no such change
        ends = np.full((count, n_changes), width, dtype=np.int64)
        lanes_after = np.full((count, n_changes + 1), start_lane, dtype=np.int64)
        amounts = np.zeros((count, n_changes))
        for c, changes in enumerate(changes_of):
            for j, (begin, end, from_lane, to_lane) in enumerate(changes):
                begins[c, j], ends[c, j] = begin, end
                lanes_after[c, j + 1 :] = to_lane
                amounts[c, j] = lane_change_x_loss_m(float(speeds[c, begin]), w, abs(to_lane - from_lane))
        for j in range(n_changes):
            # before its begin the factor is shape[0] == 0.0, and s - 0.0 is s: only the change's own span moves
            s_m -= amounts[:, j : j + 1] * shape[np.maximum(t[None, :] - begins[:, j : j + 1], 0)]
        done = (ends[:, :, None] <= t[None, None, :]).sum(axis=1)  # lane changes finished by each step
        rows = _arange(count)[:, None]
        lane_now = lanes_after[rows, done]
        changing = begins[rows, done] <= t[None, :]
        lane_next = lanes_after[rows, np.minimum(done + 1, n_changes)]
        lane_lo = np.where(changing, np.minimum(lane_now, lane_next), lane_now)
        lane_hi = np.where(changing, np.maximum(lane_now, lane_next), lane_now)
    else:
        lane_lo = lane_hi = np.full((count, width), start_lane, dtype=np.int64)
    y0 = (start_lane - 1) * w
    return OccupancyBatch(
        start_step=steps(start_time_s, dt_s),
        dt_s=dt_s,
        lengths=np.asarray(n_steps_of, dtype=np.int64) + 1,
        s_m=s_m,
        speed_mps=speeds,
        lane_lo=lane_lo,
        lane_hi=lane_hi,
        y_lo_m=(lane_lo - 1) * w,
        y_hi_m=(lane_hi - 1) * w,
        base=(start_lane, start_lane, y0, y0),
    )
