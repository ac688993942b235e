"""Time-indexed occupancy Omega(t') = (lanes(t'), s(t')) of a plan or of a vehicle's current state (paper §V-B)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mindcavs_proto import BSM, Plan

LANE_CHANGE_S = 4.0  # [s] time a lane change occupies both lanes; placeholder until the measured value lands
ACCEL_LIMIT_MPS2 = 6.0  # [m/s^2] highway-env's acceleration bound, used in both directions


@dataclass(frozen=True)
class OccupancySample:
    """One sample: at sim time `t_s` the vehicle's centre is at `s_m` and it occupies `lanes`."""

    t_s: float
    lanes: frozenset[int]
    s_m: float


@dataclass(frozen=True, eq=False)
class Occupancy:
    """Samples at `dt_s` from step `start_step` on; lanes are a contiguous interval [lane_lo, lane_hi].

    Stored as arrays (one entry per step) so conflict checks are vectorised; `samples` gives the
    sample view. Time is absolute sim time, on the step grid, so occupancies of different plans align.
    """

    start_step: int
    dt_s: float
    s_m: np.ndarray
    speed_mps: np.ndarray
    lane_lo: np.ndarray
    lane_hi: np.ndarray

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

    @property
    def samples(self) -> tuple[OccupancySample, ...]:
        return tuple(
            OccupancySample(t_s=self.t_s(i), lanes=self.lanes_at(i), s_m=float(self.s_m[i])) for i in range(len(self))
        )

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
        )

    def followed_by(self, later: Occupancy) -> Occupancy:
        """This occupancy up to `later.start_step`, then `later` (e.g. current state until a plan starts)."""
        keep = max(0, min(len(self), later.start_step - self.start_step))
        if keep == 0:
            return later
        return Occupancy(
            start_step=self.start_step,
            dt_s=self.dt_s,
            s_m=np.concatenate([self.s_m[:keep], later.s_m]),
            speed_mps=np.concatenate([self.speed_mps[:keep], later.speed_mps]),
            lane_lo=np.concatenate([self.lane_lo[:keep], later.lane_lo]),
            lane_hi=np.concatenate([self.lane_hi[:keep], later.lane_hi]),
        )


@dataclass(frozen=True)
class Conflict:
    """The first time two occupancies share a lane closer than d_safe."""

    t_s: float
    lane: int
    gap_m: float


def first_conflict(a: Occupancy, b: Occupancy, d_safe_m: float) -> Conflict | None:
    """First common step where `a` and `b` share a lane and |s_a - s_b| < d_safe_m; None if never."""
    lo_step = max(a.start_step, b.start_step)
    hi_step = min(a.end_step, b.end_step)
    if hi_step < lo_step:
        return None
    ia = slice(lo_step - a.start_step, hi_step - a.start_step + 1)
    ib = slice(lo_step - b.start_step, hi_step - b.start_step + 1)
    shared = (a.lane_lo[ia] <= b.lane_hi[ib]) & (b.lane_lo[ib] <= a.lane_hi[ia])
    gap = np.abs(a.s_m[ia] - b.s_m[ib])
    hits = np.flatnonzero(shared & (gap < d_safe_m))
    if hits.size == 0:
        return None
    i = int(hits[0])
    lane = int(max(a.lane_lo[ia][i], b.lane_lo[ib][i]))
    return Conflict(t_s=(lo_step + i) * a.dt_s, lane=lane, gap_m=float(gap[i]))


def _steps(duration_s: float, dt_s: float) -> int:
    # Round to the step grid; the epsilon keeps 0.30000000000000004 / 0.1 from becoming 4 steps.
    return int(round(duration_s / dt_s + 1e-9))


def plan_occupancy(
    plan: Plan,
    start_x_m: float,
    start_lane: int,
    start_speed_mps: float,
    start_time_s: float,
    dt_s: float,
    accel_limit_mps2: float = ACCEL_LIMIT_MPS2,
    *,
    lane_change_s: float = LANE_CHANGE_S,
) -> Occupancy:
    """Occupancy of `plan` executed from the given state at `start_time_s`.

    Primitives run in order for their `hold_s`. Speed moves toward each primitive's `speed_mps` at
    `accel_limit_mps2` (both directions). A primitive whose `target_lane` differs from the lane the
    vehicle is heading to starts a lane change that occupies both lanes (every lane in between, for a
    malformed jump) for `lane_change_s`, then the new lane. Lane changes are sequential: one that is
    asked for while another is still running starts when that one ends. The occupancy covers the
    plan's duration, or longer when the last lane change ends after it.
    """
    start_step = _steps(start_time_s, dt_s)
    bounds = np.cumsum([_steps(p.hold_s, dt_s) for p in plan.primitives])
    starts = np.concatenate([[0], bounds[:-1]])
    change_steps = max(1, _steps(lane_change_s, dt_s))

    # Lane changes as (first step, last step exclusive, from lane, to lane), sequential.
    changes: list[tuple[int, int, int, int]] = []
    heading_lane = start_lane
    free_at = 0
    for primitive, first in zip(plan.primitives, starts, strict=True):
        if primitive.target_lane != heading_lane:
            begin = max(int(first), free_at)
            changes.append((begin, begin + change_steps, heading_lane, primitive.target_lane))
            heading_lane = primitive.target_lane
            free_at = begin + change_steps
    n_steps = max(int(bounds[-1]), free_at)

    lane_lo = np.full(n_steps + 1, start_lane, dtype=np.int64)
    lane_hi = np.full(n_steps + 1, start_lane, dtype=np.int64)
    for begin, end, from_lane, to_lane in changes:
        lane_lo[begin:end] = min(from_lane, to_lane)
        lane_hi[begin:end] = max(from_lane, to_lane)
        lane_lo[end:] = to_lane
        lane_hi[end:] = to_lane

    # Within each primitive the speed ramps linearly toward its target at the limit, then holds it;
    # the last primitive's target also holds while a late lane change finishes.
    v = np.empty(n_steps + 1)
    v[0] = start_speed_mps
    ends = np.append(bounds[:-1], n_steps)
    dv_per_step = accel_limit_mps2 * dt_s
    for primitive, first, end in zip(plan.primitives, starts, ends, strict=True):
        first, end = int(first), int(end)
        if end <= first:
            continue
        delta = primitive.speed_mps - v[first]
        ramp = np.minimum(dv_per_step * np.arange(1, end - first + 1), abs(delta))
        v[first + 1 : end + 1] = v[first] + np.copysign(ramp, delta)
    # Trapezoidal integration: exact for constant acceleration within a step.
    s = start_x_m + np.concatenate([[0.0], np.cumsum(0.5 * (v[:-1] + v[1:]) * dt_s)])
    return Occupancy(start_step=start_step, dt_s=dt_s, s_m=s, speed_mps=v, lane_lo=lane_lo, lane_hi=lane_hi)


def state_occupancy(bsm: BSM, horizon_s: float, dt_s: float) -> Occupancy:
    """Constant speed in the current lane from the BSM's time for `horizon_s` (vehicles without an active plan)."""
    n = _steps(horizon_s, dt_s)
    k = np.arange(n + 1)
    return Occupancy(
        start_step=_steps(bsm.sim_time_s, dt_s),
        dt_s=dt_s,
        s_m=bsm.x_m + bsm.speed_mps * dt_s * k,
        speed_mps=np.full(n + 1, bsm.speed_mps),
        lane_lo=np.full(n + 1, bsm.lane, dtype=np.int64),
        lane_hi=np.full(n + 1, bsm.lane, dtype=np.int64),
    )
