"""Compiled (numba) conflict kernel: the batch check's per-pair rules as one loop, same answers as numpy's."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np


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
    "int64[:, ::1], int64[:, ::1], float64[:, ::1], float64[:, ::1], int64[::1], int64, float64, float64, "
    "float64, float64, float64, float64)"
)


@njit(_SIGNATURE, cache=True, nogil=True)
def pair_first_hits(
    s_a, v_a, llo_a, lhi_a, ylo_a, yhi_a, lengths, base_lo, base_hi, base_ylo, base_yhi,
    s_b, v_b, llo_b, lhi_b, ylo_b, yhi_b, valid_from, width,
    d_safe, min_headway, vehicle_length, margin, bound, grace_eps,
):  # fmt: skip
    """First conflicting column of every (plan, vehicle row) pair, -1 where none (`Traffic.conflicting_batch`).

    Per sample exactly the elementwise arithmetic of the numpy reference (`_sparse_pair_hits`), in the same
    order, without fast-math (no reassociation or fused multiply-add), so every comparison comes out the same.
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
            if b_min[r] - a_max >= bound or a_min - b_max[r] >= bound:
                continue
            first = min(valid_from[r], width - 1)
            start = valid_from[r]  # no conflict before the prediction exists
            # the pair's state at its first column: violating there, and how badly (the grace)
            graced = False
            sev0 = 0.0
            if start <= first < n_t:
                dx = s_b[r, first] - s_a[c, first]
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
                dx = s_b[r, t] - s_a[c, t]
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


def warm_up() -> None:
    """Run the kernel once on a tiny input (loads it from numba's disk cache, or compiles and stores it)."""
    f2, i2 = np.zeros((1, 2)), np.ones((1, 2), dtype=np.int64)
    lengths, valid = np.full(1, 2, dtype=np.int64), np.zeros(1, dtype=np.int64)
    pair_first_hits(f2, f2, i2, i2, f2, f2, lengths, 1, 1, 0.0, 0.0, f2, f2, i2, i2, f2, f2, valid, 2,
                    5.0, 0.8, 5.0, 0.5, 20.0, 0.05)  # fmt: skip
