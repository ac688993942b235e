"""Compiled (numba) conflict kernel: the batch check's per-pair rules as one loop, same answers as numpy's."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
from mindcavs_proto import LANE_CHANGE_X_LOSS_MAX_M


def _cache_dir() -> str:
    """A writable directory for numba's on-disk cache (site-packages may be read-only, e.g. in an image)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    for candidate in (Path(base) / "mindcavs" / "numba", Path(tempfile.gettempdir()) / "mindcavs-numba"):
        try:
            candidate.mkdir(parents=True, exist_ok=True)
            if os.access(candidate, os.W_OK):
                return str(candidate)
        except OSError:
            continue
    return str(Path(tempfile.gettempdir()))


# numba reads NUMBA_CACHE_DIR once, at import: set it first (a deployment's own setting wins)
os.environ.setdefault("NUMBA_CACHE_DIR", _cache_dir())

try:
    from numba import njit
except ImportError as error:  # pragma: no cover - the arbiter's dependencies include numba
    raise ImportError(
        "mec-arbiter needs numba for its compiled conflict kernel (pip install numba; see constraints.txt)"
    ) from error

_NO_HIT = -1
_SIGNATURE = (
    "int64[:, ::1](float64[:, ::1], float64[:, ::1], int64[:, ::1], int64[:, ::1], float64[:, ::1], "
    "float64[:, ::1], int64[::1], int64, int64, float64, float64, float64[:, ::1], float64[:, ::1], "
    "int64[:, ::1], int64[:, ::1], float64[:, ::1], float64[:, ::1], int64[::1], int64[::1], int64, float64, "
    "float64, float64, float64, float64, float64, float64)"
)
HELD_EPS_M = 1e-6  # [m] a held row (traffic.held_s) sits this much beyond the Euclidean distance (no rounding onto it)


@njit(cache=True, nogil=True, inline="always")
def _held_s(s_b, ylo_b, yhi_b, s_a, v_a, ylo_a, yhi_a, eucl_req, min_speed):
    """`traffic.held_s` of one sample, in the same order of operations."""
    p, q = ylo_b - yhi_a, ylo_a - yhi_b
    m = p if p >= q else q
    dy = 0.0 if 0.0 >= m else m
    if not (dy < eucl_req and v_a >= min_speed):
        return s_b
    w = eucl_req * eucl_req - dy * dy
    row = math.sqrt(0.0 if 0.0 >= w else w) + HELD_EPS_M
    back = s_a - row
    return back if back < s_b else s_b


@njit(_SIGNATURE, cache=True, nogil=True)
def pair_first_hits(
    s_a, v_a, llo_a, lhi_a, ylo_a, yhi_a, lengths, base_lo, base_hi, base_ylo, base_yhi,
    s_b, v_b, llo_b, lhi_b, ylo_b, yhi_b, valid_from, held, width,
    d_safe, min_headway, vehicle_length, margin, bound, grace_eps, held_min_speed,
):  # fmt: skip
    """First conflicting column of every (plan, vehicle row) pair, -1 where none (`Traffic.conflicting_batch`).

    Per sample exactly the elementwise arithmetic of the numpy reference (`_sparse_pair_hits`), in the same
    order, without fast-math (no reassociation or fused multiply-add), so every comparison comes out the same.
    A held row (`held[r]`) is taken at `traffic.held_s` of its position (`SafetyRules`).
    """
    n_plans, n_rows = s_a.shape[0], s_b.shape[0]
    out = np.full((n_plans, n_rows), _NO_HIT, dtype=np.int64)
    eucl_req = d_safe + margin
    # s ranges of every row and plan: a pair whose ranges stay `bound` apart has no sample within reach
    # (rounding is monotone: s_b - s_a >= min s_b - max s_a holds for the computed differences too)
    b_min, b_max = np.empty(n_rows), np.empty(n_rows)
    for r in range(n_rows):
        lo = hi = s_b[r, 0]
        for t in range(1, width):
            x = s_b[r, t]
            lo = x if x < lo else lo
            hi = x if x > hi else hi
        b_min[r], b_max[r] = lo, hi
    for c in range(n_plans):
        n_t = min(lengths[c], s_b.shape[1], width)
        if n_t <= 0:
            continue
        a_min = a_max = s_a[c, 0]
        for t in range(1, n_t):
            x = s_a[c, t]
            a_min = x if x < a_min else a_min
            a_max = x if x > a_max else a_max
        for r in range(n_rows):
            is_held = held[r] != 0
            if not is_held and (b_min[r] - a_max >= bound or a_min - b_max[r] >= bound):
                continue  # (a held row is taken behind the plan: its own range does not bound it)
            first = min(valid_from[r], width - 1)
            start = valid_from[r]  # no conflict before the prediction exists
            # the pair's state at its first column: violating there, and how badly (the grace)
            graced = False
            sev0 = 0.0
            if start <= first < n_t:
                sb = _held_s(s_b[r, first], ylo_b[r, first], yhi_b[r, first], s_a[c, first], v_a[c, first],
                             ylo_a[c, first], yhi_a[c, first], eucl_req, held_min_speed) if is_held else s_b[r, first]
                dx = sb - s_a[c, first]
                adx = abs(dx)
                if adx < bound:
                    shared = llo_a[c, first] <= lhi_b[r, first] and llo_b[r, first] <= lhi_a[c, first]
                    follower = v_a[c, first] if dx > 0 else v_b[r, first]
                    headway_req = vehicle_length + min_headway * follower + margin
                    lane_req = headway_req if headway_req >= d_safe else d_safe
                    p, q = ylo_b[r, first] - yhi_a[c, first], ylo_a[c, first] - yhi_b[r, first]
                    m = p if p >= q else q
                    dy = 0.0 if 0.0 >= m else m
                    dist = adx if adx >= eucl_req else math.hypot(adx, dy)
                    if (shared and adx < lane_req) or dist < eucl_req:
                        shared0 = base_lo <= lhi_b[r, first] and llo_b[r, first] <= base_hi
                        p0, q0 = ylo_b[r, first] - base_yhi, base_ylo - yhi_b[r, first]
                        m0 = p0 if p0 >= q0 else q0
                        dy0 = 0.0 if 0.0 >= m0 else m0
                        lane_sev = lane_req - adx if shared0 else -np.inf
                        eucl_sev = eucl_req - math.hypot(adx, dy0)
                        sev0 = lane_sev if lane_sev >= eucl_sev else eucl_sev
                        graced = sev0 > 0
            in_run = graced  # still inside the initial run of violations (only while graced)
            for t in range(max(start, 0), n_t):
                sb = _held_s(s_b[r, t], ylo_b[r, t], yhi_b[r, t], s_a[c, t], v_a[c, t], ylo_a[c, t], yhi_a[c, t],
                             eucl_req, held_min_speed) if is_held else s_b[r, t]
                dx = sb - s_a[c, t]
                adx = abs(dx)
                viol = False
                severity = 0.0
                if adx < bound:
                    shared = llo_a[c, t] <= lhi_b[r, t] and llo_b[r, t] <= lhi_a[c, t]
                    follower = v_a[c, t] if dx > 0 else v_b[r, t]
                    headway_req = vehicle_length + min_headway * follower + margin
                    lane_req = headway_req if headway_req >= d_safe else d_safe
                    p, q = ylo_b[r, t] - yhi_a[c, t], ylo_a[c, t] - yhi_b[r, t]
                    m = p if p >= q else q
                    dy = 0.0 if 0.0 >= m else m
                    dist = adx if adx >= eucl_req else math.hypot(adx, dy)
                    viol = (shared and adx < lane_req) or dist < eucl_req
                    if viol and in_run and t >= first:
                        lane_sev = lane_req - adx if shared else -np.inf
                        eucl_sev = eucl_req - dist
                        severity = lane_sev if lane_sev >= eucl_sev else eucl_sev
                if in_run and t >= first and not viol:
                    in_run = False  # the run ends at the first column from `first` on without a violation
                if not viol:
                    continue
                if in_run and t >= first and severity <= sev0 + grace_eps:
                    continue  # tolerated: where they already were, no worse
                out[c, r] = t
                break
    return out


_OCC_SIGNATURE = (
    "int64(int64[::1], int64[::1], float64[::1], float64[::1], float64, int64, float64, float64, float64, float64, "
    "float64, int64, float64, float64, float64[::1], float64[::1], int64[::1], float64[:, ::1], float64[:, ::1], "
    "int64[:, ::1], int64[:, ::1], int64)"
)


@njit(_OCC_SIGNATURE, cache=True, nogil=True)
def occupancy_rows(
    offsets, p_lane, p_speed, p_hold, dt, start_lane, start_speed, start_x, band, acc_h, h,
    change_steps, scale, eps, powers, loss_shape, lengths, s_out, v_out, lo_out, hi_out, fill,
):  # fmt: skip
    """`plan_occupancy_batch`'s rows, element for element the same arithmetic (see there), two passes.

    Pass `fill=0`: only the lengths (samples per plan) into `lengths`; returns the width (longest plan + 1).
    Pass `fill=1`: the rows, padded as there; returns the width, or -1 when `powers`/`loss_shape` are too short.
    Primitives are flat (`offsets[c]:offsets[c + 1]` are plan c's), holds and speeds as given.
    """
    count = offsets.shape[0] - 1
    width = 0
    max_changes = 0
    for c in range(count):
        total_s, heading, free_at, first, bound, n_changes = 0.0, start_lane, 0, 0, 0, 0
        for k in range(offsets[c], offsets[c + 1]):
            total_s += p_hold[k]
            bound = int(np.rint(total_s / dt + eps))
            if p_lane[k] != heading:
                begin = first if first >= free_at else free_at
                heading = p_lane[k]
                free_at = begin + change_steps
                n_changes += 1
            first = bound
        n_steps = bound if bound >= free_at else free_at
        lengths[c] = n_steps + 1
        width = max(width, n_steps + 1)
        max_changes = max(max_changes, n_changes)
    if fill == 0:
        return width
    if 2 * (width - 1) + 1 > powers.shape[0] or width > loss_shape.shape[0]:
        return -1
    sub_width = 2 * (width - 1) + 1
    v_sub = np.zeros(sub_width)
    begins = np.empty(max_changes + 1, dtype=np.int64)
    ends = np.empty(max_changes + 1, dtype=np.int64)
    lanes_after = np.empty(max_changes + 1, dtype=np.int64)
    amounts = np.empty(max_changes + 1)
    seg_target = np.empty(offsets[-1] + 1)
    seg_n = np.empty(offsets[-1] + 1, dtype=np.int64)
    for c in range(count):
        # bounds, lane changes and raw speed segments (merged on the fly, as speed_profile merges them)
        total_s, heading, free_at, first, prev, bound, n_changes, n_seg = 0.0, start_lane, 0, 0, 0, 0, 0, 0
        lanes_after[0] = start_lane
        for k in range(offsets[c], offsets[c + 1]):
            total_s += p_hold[k]
            bound = int(np.rint(total_s / dt + eps))
            if p_lane[k] != heading:
                begin = first if first >= free_at else free_at
                begins[n_changes], ends[n_changes] = begin, begin + change_steps
                lanes_after[n_changes + 1] = p_lane[k]
                amounts[n_changes] = abs(p_lane[k] - heading)  # lanes crossed; the loss is made below
                heading = p_lane[k]
                free_at = begin + change_steps
                n_changes += 1
            first = bound
            n = bound - prev
            if n > 0:
                if n_seg > 0 and abs(seg_target[n_seg - 1] - p_speed[k]) < eps:
                    seg_n[n_seg - 1] += n
                else:
                    seg_target[n_seg], seg_n[n_seg] = p_speed[k], n
                    n_seg += 1
            prev = bound
        n_steps = bound if bound >= free_at else free_at
        if n_steps > bound:  # the last target also holds while a late lane change finishes
            last_speed = p_speed[offsets[c + 1] - 1]
            n = n_steps - bound
            if n_seg > 0 and abs(seg_target[n_seg - 1] - last_speed) < eps:
                seg_n[n_seg - 1] += n
            else:
                seg_target[n_seg], seg_n[n_seg] = last_speed, n
                n_seg += 1
        begins[n_changes] = width  # sentinel: no such change
        for j in range(n_changes + 1, max_changes + 1):
            lanes_after[j] = lanes_after[n_changes]
        # substep speeds: the closed form per segment
        v_sub[:] = 0.0
        v_sub[0] = start_speed
        j0 = 0
        v = start_speed
        for g in range(n_seg):
            target, m = seg_target[g], 2 * seg_n[g]
            gap = target - v
            if abs(gap) < 1e-12:
                for k in range(1, m + 1):
                    v_sub[j0 + k] = v
            elif abs(gap) > band + eps:
                clipped = min(m, math.ceil((abs(gap) - band) / acc_h - eps))
                step = math.copysign(acc_h, gap)
                v_c = v + step * clipped
                rest = target - v_c
                for k in range(1, m + 1):
                    if k <= clipped:
                        v_sub[j0 + k] = v + step * k
                    else:
                        v_sub[j0 + k] = target - rest * powers[k - clipped]
                v = v_c if clipped == m else target - rest * powers[m - clipped]
            else:
                for k in range(1, m + 1):
                    v_sub[j0 + k] = target - gap * powers[k]
                v = target - gap * powers[m]
            j0 += m
        for i in range(width):
            v_out[c, i] = v_sub[2 * i]
        acc = 0.0
        s_out[c, 0] = start_x + 0.0
        for j in range(sub_width - 1):
            acc += v_sub[j]
            if j % 2 == 1:
                s_out[c, (j + 1) // 2] = start_x + acc * h
        for j in range(n_changes):
            crossed = amounts[j]
            speed = v_out[c, begins[j]]
            loss = scale * crossed / (1.0 if 1.0 > speed else speed)
            amount = LANE_CHANGE_X_LOSS_MAX_M if LANE_CHANGE_X_LOSS_MAX_M < loss else loss
            for t in range(begins[j], width):
                s_out[c, t] -= amount * loss_shape[t - begins[j]]
        done = 0
        for t in range(width):
            while done < n_changes and ends[done] <= t:
                done += 1
            now = lanes_after[done]
            if max_changes > 0 and begins[done] <= t:
                nxt = lanes_after[min(done + 1, max_changes)]
                lo_out[c, t] = min(now, nxt)
                hi_out[c, t] = max(now, nxt)
            else:
                lo_out[c, t] = now
                hi_out[c, t] = now
    return width


def warm_up() -> None:
    """Run the kernels once on tiny inputs (loads them from numba's disk cache, or compiles and stores them)."""
    f2, i2 = np.zeros((1, 2)), np.ones((1, 2), dtype=np.int64)
    lengths, valid = np.full(1, 2, dtype=np.int64), np.zeros(1, dtype=np.int64)
    for held in (valid, lengths // 2):
        pair_first_hits(f2, f2, i2, i2, f2, f2, lengths, 1, 1, 0.0, 0.0, f2, f2, i2, i2, f2, f2, valid, held, 2,
                        5.0, 0.8, 5.0, 0.5, 20.0, 0.05, 0.6)  # fmt: skip
    offsets, lanes = np.array([0, 1], dtype=np.int64), np.array([2], dtype=np.int64)
    table = np.ones(8)
    for fill in (0, 1):
        occupancy_rows(offsets, lanes, np.ones(1), np.full(1, 0.1), 0.1, 1, 1.0, 0.0, 3.6, 0.3, 0.05, 1, 7.7,
                       1e-9, table, table, np.empty(1, dtype=np.int64), f2, f2, i2, i2, fill)  # fmt: skip
