"""Benchmark of the vehicle agent's safety filter: wall time per `SafetyFilter.filter` call, printed as JSON.

Run: `.venv/bin/python services/vehicle-agent/benchmarks/bench_filter.py [--repeat N]`. It drives closed loops
(approach to a slow leader, a leader braking to a stop, a cut-in 8 m ahead) with the conductor's speed controller
(a = (u - v) / 0.6 s, ±6 m/s², 2 substeps) and times every call: the fast path (nothing to correct) separately from
the steps where the QP is solved, warm-started and cold-started. Numbers, not a test.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from mindcavs_proto import BSM, RoadSpec
from vehicle_agent.domain.perception import observe
from vehicle_agent.domain.safety_filter import SafetyFilter

ROAD = RoadSpec(lanes_count=4, speed_limit_mps=13.8889)


def _bsm(vehicle_id: str, x_m: float, lane: int, speed_mps: float, step: int) -> BSM:
    return BSM(vehicle_id=vehicle_id, step=step, sim_time_s=round(step * 0.1, 6), x_m=x_m, y_m=(lane - 1) * 4.0,
               speed_mps=speed_mps, heading_rad=0.0, lane=lane)


def _advance(v_mps: float, x_m: float, target_mps: float) -> tuple[float, float]:
    for _ in range(2):
        a = max(-6.0, min(6.0, (target_mps - v_mps) / 0.6))
        x_m += v_mps * 0.05
        v_mps = max(0.0, v_mps + a * 0.05)
    return v_mps, x_m


def _scenarios():
    # (ego speed, leader gap, leader speed, leader speed after step 20)
    yield 13.8889, 40.0, 3.0, 3.0
    yield 11.1111, 20.0, 11.1111, 0.0
    yield 11.1111, 8.0, 13.0, 13.0
    yield 11.1111, 120.0, 11.1111, 11.1111  # nothing to correct: fast path


def run(warm: bool, repeat: int) -> tuple[list[float], list[float], list[int]]:
    fast, qp, iters = [], [], []
    flt = SafetyFilter(ROAD, warm_start=warm)
    for _ in range(repeat):
        for v0, gap, vl0, vl1 in _scenarios():
            flt.reset()
            x, v, xl, vl = 0.0, v0, gap, vl0
            for step in range(150):
                vl = vl1 if step >= 20 else vl0
                obs = observe("E", [_bsm("E", x, 1, v, step), _bsm("L", xl, 1, vl, step)], ROAD, step, step * 0.1)
                started = time.perf_counter()
                _, u, info = flt.filter(obs, 1, 13.8889 if v0 > 12 else 11.1111)
                elapsed = time.perf_counter() - started
                (qp if info.active else fast).append(elapsed)
                if info.active:
                    iters.append(info.iterations)
                v, x = _advance(v, x, u)
                xl += vl * 0.1
    return fast, qp, iters


def _stats(samples: list[float]) -> dict[str, float]:
    arr = np.asarray(samples) * 1e3
    return {"n": int(arr.size), "p50_ms": round(float(np.percentile(arr, 50)), 4),
            "p99_ms": round(float(np.percentile(arr, 99)), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    fast, warm_qp, warm_iters = run(True, args.repeat)
    _, cold_qp, cold_iters = run(False, args.repeat)
    print(json.dumps({
        "fast_path": _stats(fast),
        "qp_warm": _stats(warm_qp) | {"iterations_p50": float(np.median(warm_iters))},
        "qp_cold": _stats(cold_qp) | {"iterations_p50": float(np.median(cold_iters))},
    }))


if __name__ == "__main__":
    main()
