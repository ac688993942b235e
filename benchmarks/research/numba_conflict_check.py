"""Research prototype, not part of the product: the batch conflict check as a numba kernel, against numpy.

It answers one question for a project decision (the arbiter's compute targets): how much would compiling the
hottest kernel of the revision search buy, with results identical to today's? numba is not among the
project's chosen packages, so this runs in a separate environment:

    python3 -m venv /tmp/nbenv && /tmp/nbenv/bin/pip install numba numpy==2.4.6
    /tmp/nbenv/bin/python benchmarks/research/numba_conflict_check.py

It records every `Traffic.conflicting_batch` call of the arbiter compute benchmark at 50 plans (150
arbitrations), re-runs each with the kernel, requires the very same answers (conflicting ids in order and
the first conflicting column), and prints the time per call of both, as JSON.
"""

from __future__ import annotations

import json
import math
import sys
import sysconfig
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT / "src"), str(ROOT / "proto/src"), str(ROOT / "services/mec-arbiter/src")]
# the project's other dependencies (pydantic, ...) from its own venv, after this environment's numba and numpy
sys.path.append(sysconfig.get_path("purelib", vars={"base": str(ROOT / ".venv"), "platbase": str(ROOT / ".venv")}))

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

GRACE_EPS_M = 0.05  # traffic._GRACE_EPS_M


@njit(cache=True)
def _first_hits(b_len, b_s, b_v, b_llo, b_lhi, b_ylo, b_yhi, base, t_s, t_v, t_llo, t_lhi, t_ylo, t_yhi,
                valid_from, has_late, width, bound, rules):  # fmt: skip
    """(plans x vehicles) first conflicting column, -1 for none: `Traffic._sparse_pair_hits`' rules, per sample."""
    d_safe, headway_s, length, margin = rules
    eucl_req = d_safe + margin
    base_lo, base_hi, base_ylo, base_yhi = base
    hits = np.full((b_s.shape[0], t_s.shape[0]), -1, np.int64)
    for c in range(b_s.shape[0]):
        n = min(b_len[c], width)
        for r in range(t_s.shape[0]):
            first = min(valid_from[r], width - 1) if has_late else 0
            graced, initial_run, sev0 = False, True, 0.0
            for j in range(n):
                if has_late and j < valid_from[r]:
                    continue
                dx = t_s[r, j] - b_s[c, j]
                adx = abs(dx)
                if not adx < bound:  # beyond every rule's reach: no violation here
                    if j >= first:
                        initial_run = False
                    continue
                shared = b_llo[c, j] <= t_lhi[r, j] and t_llo[r, j] <= b_lhi[c, j]
                follower_v = b_v[c, j] if dx > 0 else t_v[r, j]
                lane_req = max(length + headway_s * follower_v + margin, d_safe)
                dy = max(0.0, max(t_ylo[r, j] - b_yhi[c, j], b_ylo[c, j] - t_yhi[r, j]))
                dist = adx if not adx < eucl_req else math.hypot(adx, dy)
                violated = (shared and adx < lane_req) or dist < eucl_req
                if j == first and violated:  # already too close where the vehicles are now?
                    shared0 = base_lo <= t_lhi[r, j] and t_llo[r, j] <= base_hi
                    dy0 = max(0.0, max(t_ylo[r, j] - base_yhi, base_ylo - t_yhi[r, j]))
                    sev0 = max(lane_req - adx if shared0 else -np.inf, eucl_req - math.hypot(adx, dy0))
                    graced = sev0 > 0
                if violated:
                    if graced and initial_run and j >= first:
                        if max(lane_req - adx if shared else -np.inf, eucl_req - dist) <= sev0 + GRACE_EPS_M:
                            continue  # the pre-existing situation, no worse than at the start
                    hits[c, r] = j
                    break
                if j >= first:
                    initial_run = False
    return hits


def numba_conflicting_batch(traffic, batch, rules) -> list[tuple[tuple[str, ...], int | None]]:
    width = min(batch.s_m.shape[1], traffic.s.shape[1])
    reach = rules.vehicle_length_m + rules.min_headway_s * max(traffic.v_max, float(batch.speed_mps.max()))
    bound = max(reach + rules.margin_m, rules.d_safe_m + rules.margin_m)
    base = tuple(float(x) for x in batch.base)
    hits = _first_hits(batch.lengths, batch.s_m, batch.speed_mps, batch.lane_lo, batch.lane_hi, batch.y_lo_m,
                       batch.y_hi_m, base, traffic.s, traffic.v, traffic.llo, traffic.lhi, traffic.ylo, traffic.yhi,
                       traffic.valid_from, bool(traffic.valid_from.any()), width, bound,
                       (rules.d_safe_m, rules.min_headway_s, rules.vehicle_length_m, rules.margin_m))  # fmt: skip
    out: list[tuple[tuple[str, ...], int | None]] = [((), None)] * hits.shape[0]
    for c, r in zip(*(a.tolist() for a in np.nonzero(hits >= 0)), strict=True):
        found, earliest = out[c]
        j = int(hits[c, r])
        out[c] = ((*found, traffic.ids[r]), j if earliest is None else min(earliest, j))
    return out


def main() -> None:
    from mec_arbiter.domain import traffic as traffic_module

    from mindcavs.commands.bench_arbiter import bench_compute

    calls = []
    numpy_check = traffic_module.Traffic.conflicting_batch

    def record(self, batch, rules):
        calls.append((self, batch, rules, numpy_check(self, batch, rules)))
        return calls[-1][3]

    traffic_module.Traffic.conflicting_batch = record
    bench_compute(50, 150)
    traffic_module.Traffic.conflicting_batch = numpy_check
    started = time.perf_counter()
    numba_conflicting_batch(*calls[0][:3])
    compile_s = time.perf_counter() - started
    differing = sum(numba_conflicting_batch(t, b, r) != list(out) for t, b, r, out in calls)
    timings = {}
    for name, check in (("numpy", numpy_check), ("numba", numba_conflicting_batch)):
        best = math.inf
        for _ in range(5):
            started = time.perf_counter()
            for t, b, r, _ in calls:
                check(t, b, r)
            best = min(best, time.perf_counter() - started)
        timings[f"{name}_us_per_call"] = round(best / len(calls) * 1e6, 1)
    print(json.dumps({"calls": len(calls), "candidates": sum(len(b) for _, b, _, _ in calls),
                      "differing_calls": differing, "first_call_s": round(compile_s, 2), **timings}))  # fmt: skip


if __name__ == "__main__":
    main()
