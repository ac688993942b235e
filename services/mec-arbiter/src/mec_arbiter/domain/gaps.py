"""Gap alignment: from the predicted traffic, the speed that brings a vehicle level with a gap in the next lane."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .occupancy import Dynamics, speed_profile, steps
from .traffic import SafetyRules, Traffic

# Holds of the aligning phase tried, shortest first: the sooner the change, the sooner the goal.
ALIGN_HOLDS_S = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0)
# [m] aim this far inside the gap's admissible interval (when it is that wide): predictions of the others carry
# the BSMs' noise and a constant-speed guess, so aiming at the edge of the headway rule fails in the world
AIM_INSIDE_M = 2.0
# [m/s] how fast a prediction of a vehicle without a plan (constant speed from its BSM) drifts from what it does: the
# aim moves this much further inside per second of hold, up to the gap's middle
PREDICTION_DRIFT_MPS = 0.5
MAX_GAPS_PER_HOLD = 3  # the gaps whose admissible interval is nearest to where the vehicle would be anyway
_SOLVE_STEPS = 12
_SOLVE_TOL_M = 0.02
_EPS = 1e-9


@dataclass(frozen=True)
class GapAlignment:
    """Drive `hold_s` in the current lane at `speed_mps`, then change lanes at `gap_speed_mps`."""

    hold_s: float
    speed_mps: float
    gap_speed_mps: float
    behind_id: str | None  # the vehicle the gap is in front of (None: open behind)
    ahead_id: str | None  # the vehicle the gap is behind (None: open ahead)
    shift_m: float  # how far the aligning phase moves the vehicle against driving on at its start speed


@dataclass(frozen=True)
class AlignBounds:
    """The start state and the limits an aligning phase must respect (those of the plan's form check)."""

    x_m: float
    speed_mps: float
    speed_cap_mps: float
    accel_mps2: float
    decel_mps2: float
    dt_s: float
    speed_floor_mps: float = 0.0  # the aligning phase never drives slower (ArbiterLimits.revision_floor_mps)


def _distance_m(v0: float, target_mps: float, n_steps: int, dt_s: float, dynamics: Dynamics) -> float:
    """Distance [m] covered in `n_steps` steps tracking `target_mps` from `v0`.

    Joint revision aligns the same request with the gaps of a dozen traffics that differ in one vehicle: the
    same few (start speed, target, hold) come back every time, so the results are kept. The signs of the
    speeds are part of the key (0.0 == -0.0 as keys, but they are not the same input).
    """
    return _distance_cached(v0, math.copysign(1.0, v0), target_mps, math.copysign(1.0, target_mps), n_steps, dt_s,
                            dynamics)


@lru_cache(maxsize=1 << 14)
def _distance_cached(v0: float, _v0_sign: float, target_mps: float, _target_sign: float, n_steps: int, dt_s: float,
                     dynamics: Dynamics) -> float:
    return float(speed_profile(v0, [(target_mps, n_steps)], dt_s, dynamics)[1][-1])


def _speed_for(distance_m: float, lo_mps: float, hi_mps: float, d_lo: float, d_hi: float,
               v0: float, n_steps: int, dt_s: float, dynamics: Dynamics) -> float:
    """The target speed whose phase covers `distance_m`: distance grows with the target speed (with a kink where
    the controller stops being acceleration-bound), so regula falsi with the Illinois step brackets it."""
    a, fa, b, fb = lo_mps, d_lo - distance_m, hi_mps, d_hi - distance_m
    if fa >= 0:
        return a
    if fb <= 0:
        return b
    v = a
    side = 0
    for _ in range(_SOLVE_STEPS):
        v = (a * fb - b * fa) / (fb - fa)
        fv = _distance_m(v0, v, n_steps, dt_s, dynamics) - distance_m
        if abs(fv) < _SOLVE_TOL_M:
            break
        if fv < 0:
            a, fa = v, fv
            if side == -1:
                fb /= 2
            side = -1
        else:
            b, fb = v, fv
            if side == 1:
                fa /= 2
            side = 1
    return v


def gap_alignments(
    traffic: Traffic,
    target_lane: int,
    bounds: AlignBounds,
    rules: SafetyRules,
    dynamics: Dynamics,
    holds_s: tuple[float, ...] = ALIGN_HOLDS_S,
    memo: dict | None = None,
) -> list[GapAlignment]:
    """Aligning phases toward the gaps of `target_lane` the vehicle can reach, ordered by least deviation.

    At the end of each hold, the vehicles predicted in the target lane (plans in D, or BSM states) are sorted by
    position; between two neighbours (or beyond the last one) a gap admits the vehicle where the headway rule holds
    both ways (length + headway x follower speed + margin). The phase's speed is chosen (within the acceleration
    bounds) to arrive there, aiming `AIM_INSIDE_M` + `PREDICTION_DRIFT_MPS` x hold inside the interval (its middle
    if it is narrower); the change then runs at the gap's speed.
    Whether a candidate built from an alignment really is conflict-free is the validator's to say.
    `memo` keeps each hold's alignments by what they are made of (the vehicles in the lane at that step, their
    positions and speeds bit for bit): joint revision asks again with traffics that differ in one vehicle only.
    """
    out: list[GapAlignment] = []
    if len(traffic) == 0:
        return out
    v0 = bounds.speed_mps
    width = traffic.s.shape[1]
    for hold in holds_s:
        col = steps(hold, bounds.dt_s)
        if col >= width:
            break
        v_lo = max(0.0, bounds.speed_floor_mps, v0 - bounds.decel_mps2 * hold)
        v_hi = min(bounds.speed_cap_mps, v0 + bounds.accel_mps2 * hold)
        if v_hi < v_lo:
            continue
        in_lane = ((traffic.llo[:, col] <= target_lane) & (traffic.lhi[:, col] >= target_lane)
                   & (traffic.valid_from <= col))
        rows = np.flatnonzero(in_lane)
        order = rows[np.argsort(traffic.s[rows, col], kind="stable")]
        s_col, v_col = traffic.s[order, col], traffic.v[order, col]
        ids = tuple(traffic.ids[r] for r in order.tolist())
        key = (hold, target_lane, bounds, rules, dynamics, ids, s_col.tobytes(), v_col.tobytes())
        found = memo.get(key) if memo is not None else None
        if found is None:
            found = _alignments_at(hold, col, v_lo, v_hi, s_col.tolist(), v_col.tolist(), ids, bounds, rules, dynamics)
            if memo is not None:
                memo[key] = found
        out.extend(found)
    out.sort(key=lambda a: (round(abs(a.shift_m), 1), a.hold_s, a.speed_mps))
    return out


def _alignments_at(
    hold: float,
    col: int,
    v_lo: float,
    v_hi: float,
    s: list[float],
    v: list[float],
    ids: tuple[str, ...],
    bounds: AlignBounds,
    rules: SafetyRules,
    dynamics: Dynamics,
) -> list[GapAlignment]:
    """The alignments of one hold (`col` steps), given the target lane's vehicles at its end sorted by position."""
    v0, x0 = bounds.speed_mps, bounds.x_m
    d_lo = _distance_m(v0, v_lo, col, bounds.dt_s, dynamics)
    d_hi = _distance_m(v0, v_hi, col, bounds.dt_s, dynamics)
    d_nat = _distance_m(v0, v0, col, bounds.dt_s, dynamics)
    gaps = []
    for k in range(len(s) + 1):
        behind = k - 1 if k > 0 else None
        ahead = k if k < len(s) else None
        speeds = [v[j] for j in (behind, ahead) if j is not None]
        gap_v = min(bounds.speed_cap_mps, max(0.0, sum(speeds) / len(speeds))) if speeds else v0
        lo = (s[behind] + rules.vehicle_length_m + rules.min_headway_s * v[behind] + rules.margin_m
              if behind is not None else -math.inf)
        hi = (s[ahead] - rules.vehicle_length_m - rules.min_headway_s * gap_v - rules.margin_m
              if ahead is not None else math.inf)
        if hi < lo:
            continue
        aim_m = AIM_INSIDE_M + PREDICTION_DRIFT_MPS * hold
        inside = min(aim_m, (hi - lo) / 2) if math.isfinite(hi - lo) else aim_m
        # where the vehicle may be, relative to its start, with room to spare, and reachable in this hold
        want_lo = max(lo + inside - x0, d_lo)
        want_hi = min(hi - inside - x0, d_hi)
        if want_hi < want_lo:
            continue
        distance = min(max(d_nat, want_lo), want_hi)
        gaps.append((abs(distance - d_nat), distance, gap_v, (ids[behind] if behind is not None else None,
                                                              ids[ahead] if ahead is not None else None)))
    gaps.sort(key=lambda g: (g[0], g[1]))
    out = []
    for _shift, distance, gap_v, (behind_id, ahead_id) in gaps[:MAX_GAPS_PER_HOLD]:
        speed = _speed_for(distance, v_lo, v_hi, d_lo, d_hi, v0, col, bounds.dt_s, dynamics)
        speed = math.floor(speed * 1e4) / 1e4
        out.append(GapAlignment(hold, speed, gap_v, behind_id, ahead_id, round(distance - d_nat, 6)))
    return out
