"""Golden decisions: a fixed, seeded set of batches decided by the arbiter, to prove an optimisation changes nothing.

`python tests/unit/mec_arbiter/golden.py` rewrites `data/golden_decisions.jsonl` from the current implementation;
do that only when a decision is *meant* to change (and say why in the commit). The cases mix what a run
produces (keep lane, speed changes, one and several lane changes, exits, emergencies, several requests of
one step, plans of D started earlier) with malformed and infeasible plans, in mind and FCFS mode, plus the
workload of `mindcavs bench arbiter` (a new vehicle among 10/50/200 planned ones asking for 1-3 lane changes).
Each row holds the decision (kind, approved plan, effective step, rationale, verdict) and the audit record's
`context` and `replay` fields: how many plans and BSMs they hold and a SHA-256 of their canonical JSON (the
whole fields, so the file stays small while any change in them shows).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mec_arbiter.domain import ArbiterLimits, RulesReasoner
from mec_arbiter.service import ArbiterService, TimedOutcome
from mindcavs_proto import (
    BSM,
    ActivePlan,
    AuditRecord,
    Intent,
    IntentRequest,
    Observation,
    Plan,
    PlanPrimitive,
    RunInfo,
    ScenarioSpec,
    SceneGrid,
    Tick,
)

GOLDEN = Path(__file__).with_name("data") / "golden_decisions.jsonl"
# the same for every row: left out of the file to keep it small (`_row` checks them on the live decisions)
CONSTANT_FIELDS = {"mec_id": "golden", "schema_version": 1, "reasoner": "rules"}
DIGEST_HEX = 32  # 128 bits of SHA-256: enough to tell any two versions apart
DT_S = 0.1
LIMIT_MPS = 13.8889
SCENE = SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....E....",) * 4)


def _prim(lane: int, speed: float, hold: float) -> PlanPrimitive:
    if math.isfinite(speed) and speed >= 0 and hold > 0:
        return PlanPrimitive(target_lane=lane, speed_mps=speed, hold_s=hold)
    return PlanPrimitive.model_construct(target_lane=lane, speed_mps=speed, hold_s=hold)  # malformed on purpose


def _spec(name: str, lanes: list[int], xs: list[float], vs: list[float], exit_at: float | None) -> ScenarioSpec:
    road: dict[str, Any] = {"lanes_count": 4, "length_m": 20_000.0, "speed_limit_mps": LIMIT_MPS}
    if exit_at is not None:
        road["exit"] = {"start_x_m": exit_at, "length_m": 200.0}
    return ScenarioSpec.model_validate(
        {
            "name": name,
            "road": road,
            "vehicles": [
                {"vehicle_id": f"V{i}", "lane": ln, "x_m": x, "speed_mps": v, "goal": "keep lane"}
                for i, (ln, x, v) in enumerate(zip(lanes, xs, vs, strict=True))
            ],
            "timeout_s": 600.0,
        }
    )


def _bsm(vid: str, lane: int, x: float, v: float, step: int) -> BSM:
    t = round(step * DT_S, 9)
    return BSM(
        vehicle_id=vid, step=step, sim_time_s=t, x_m=x, y_m=(lane - 1) * 4.0, speed_mps=v, heading_rad=0.0, lane=lane
    )


def _request_plan(
    rng: np.random.Generator, lane: int, v: float, exit_lane: int | None
) -> tuple[str, list[PlanPrimitive]]:
    """A plan as vehicles propose them (mostly well-formed), or a malformed / infeasible one."""
    r = rng.random()
    if r < 0.22:  # keep lane, adjust speed
        target = float(np.clip(v + rng.uniform(-3.0, 3.0), 0.0, LIMIT_MPS))
        return "adjust_speed", [_prim(lane, target, float(rng.choice([2.0, 4.0, 6.0])))]
    if r < 0.55:  # one lane change
        to = lane + int(rng.choice([-1, 1]))
        to = 2 if to < 1 else (3 if to > 4 else to)
        return "lane_change_left" if to < lane else "lane_change_right", [
            _prim(to, v, 2.5),
            _prim(to, v, float(rng.choice([2.0, 3.0, 5.0]))),
        ]
    if r < 0.80:  # two or three lane changes
        goal = int(rng.choice([g for g in (1, 4) if g != lane] or [2]))
        step = 1 if goal > lane else -1
        lanes = list(range(lane + step, goal + step, step))
        speed = v if rng.random() < 0.7 else float(np.clip(v + 1.5, 0, LIMIT_MPS))
        return "multi_lane_change", [*(_prim(ln, speed, 2.5) for ln in lanes), _prim(lanes[-1], speed, 2.0)]
    if r < 0.86 and exit_lane is not None:  # towards the exit
        lanes = list(range(lane + 1, exit_lane + 1))
        return "take_exit", [*(_prim(ln, v, 2.5) for ln in lanes), _prim(exit_lane, v, 2.0)]
    if r < 0.90:  # an emergency-style slow down
        return "yield", [_prim(lane, max(0.0, v - 4.0), 2.0), _prim(lane, max(0.0, v - 4.0), 3.0)]
    kind = int(rng.integers(0, 6))  # malformed or infeasible
    if kind == 0:
        return "keep_lane", [_prim(lane, float("nan"), 2.0)]
    if kind == 1:
        return "multi_lane_change", [_prim(min(4, lane + 2) if lane <= 2 else lane - 2, v, 2.5)]
    if kind == 2:
        return "lane_change_right", [_prim(7, v, 2.5)]
    if kind == 3:
        return "adjust_speed", [_prim(lane, min(LIMIT_MPS, v + 8.0), 1.0)]
    if kind == 4:
        return "adjust_speed", [_prim(lane, LIMIT_MPS + 3.0, 3.0)]
    return "keep_lane", [_prim(lane, v, 0.0)]


def traffic_case(
    name: str,
    n: int,
    seed: int,
    steps: int,
    max_batch: int,
    mode: str = "mind",
    exit_at: float | None = None,
    gaps_m: tuple[float, float] = (10.0, 60.0),
) -> Iterator[dict[str, Any]]:
    """Decisions of `steps` batches in a region of `n` vehicles on 4 lanes, ~60 % of them with a plan in D."""
    rng = np.random.default_rng(seed)
    lanes = [1 + i % 4 for i in range(n)]
    xs, vs = [], []
    lane_x = {1: 0.0, 2: 3.0, 3: 6.0, 4: 9.0}
    lane_v = {1: 13.0, 2: 12.0, 3: 11.0, 4: 10.0}  # faster on the left, as on a real highway
    for ln in lanes:
        lane_x[ln] += float(rng.uniform(*gaps_m))
        xs.append(lane_x[ln])
        vs.append(float(np.clip(lane_v[ln] + rng.normal(0.0, 0.6), 0.0, LIMIT_MPS)))
    spec = _spec(name, lanes, xs, vs, exit_at)
    run = RunInfo(run_id=name, scenario=spec, mode=mode, seed=seed)
    arb = _arbiter(run)
    exit_lane = spec.road.exit_lane

    def state(i: int, step: int) -> tuple[int, float, float]:
        return lanes[i], xs[i] + vs[i] * step * DT_S, vs[i]

    arb.on_tick(Tick(run_id=name, step=0, sim_time_s=0.0, bsms=tuple(_bsm(f"V{i}", *state(i, 0), 0) for i in range(n))))
    for i in range(n):  # D: plans approved before the window, some started in the past
        if rng.random() > 0.6:
            continue
        ln, x, v = state(i, 0)
        r = rng.random()
        if r < 0.4:
            prims = (PlanPrimitive(target_lane=ln, speed_mps=v, hold_s=7.5),)
        elif r < 0.8:
            to = ln + (1 if ln < 4 and (ln == 1 or rng.random() < 0.5) else -1)
            prims = (
                PlanPrimitive(target_lane=to, speed_mps=v, hold_s=2.5),
                PlanPrimitive(target_lane=to, speed_mps=v, hold_s=5.0),
            )
        else:
            to_v = float(np.clip(v + rng.choice([-2.0, 2.0]), 0.0, LIMIT_MPS))
            prims = (PlanPrimitive(target_lane=ln, speed_mps=to_v, hold_s=4.0),)
        start = int(rng.integers(-10, 3))
        active = ActivePlan(
            vehicle_id=f"V{i}",
            request_id=f"V{i}-old",
            plan=Plan(primitives=prims),
            start_step=max(0, start),
            start_sim_time_s=round(max(0, start) * DT_S, 9),
            start_x_m=x + v * max(0, start) * DT_S,
            start_lane=ln,
            start_speed_mps=v,
        )
        arb.restore(active, end_step=max(0, start) + int(round(active.plan.duration_s / DT_S)))
    for step in range(1, steps + 1):
        bsms = tuple(_bsm(f"V{i}", *state(i, step), step) for i in range(n))
        arb.on_tick(Tick(run_id=name, step=step, sim_time_s=round(step * DT_S, 9), bsms=bsms))
        chosen = rng.choice(n, size=int(rng.integers(1, max_batch + 1)), replace=False)
        requests = []
        for j, i in enumerate(sorted(int(c) for c in chosen)):
            ln, x, v = state(i, step - 1)
            maneuver, prims = _request_plan(rng, ln, v, exit_lane)
            t = round((step - 1) * DT_S, 9)
            sim_time = t if rng.random() < 0.8 else round(t - 0.05 * j, 9)
            requests.append(
                IntentRequest(
                    request_id=f"{name}:V{i}:{step}",
                    run_id=name,
                    vehicle_id=f"V{i}",
                    step=step - 1,
                    sim_time_s=max(0.0, sim_time),
                    intent=Intent(
                        goal="keep lane",
                        maneuver=maneuver,
                        horizon_s=max(0.5, sum(p.hold_s for p in prims if math.isfinite(p.hold_s) and p.hold_s > 0)),
                        priority_class="emergency" if rng.random() < 0.08 else "normal",
                        constraints={"max_speed_mps": float(rng.choice([LIMIT_MPS] * 5 + [12.5]))},
                    ),
                    plan=Plan.model_construct(primitives=tuple(prims)),
                    observation=Observation(
                        vehicle_id=f"V{i}",
                        step=step - 1,
                        sim_time_s=t,
                        x_m=x,
                        y_m=(ln - 1) * 4.0,
                        heading_rad=0.0,
                        speed_mps=v,
                        lane=ln,
                        scene=SCENE,
                    ),
                )
            )
        for outcome in arb.decide_iter(requests, decided_step=step):
            yield _row(name, arb, outcome)


def _arbiter(run: RunInfo) -> ArbiterService:
    arb = ArbiterService("golden", RulesReasoner(), ArbiterLimits(), "golden", keep_replay=True, wall_clock=lambda: 0.0)
    arb.start_run(run)
    return arb


def canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def audit_fields(record: AuditRecord) -> dict[str, Any]:
    """What a decision's audit record was taken against: D (`context`) and the replay context, as compared."""
    context = [p.model_dump(mode="json") for p in record.context]
    replay = record.replay.model_dump(mode="json") if record.replay is not None else None
    return {
        "context_plans": len(context),
        "replay_bsms": len(replay["bsms"]) if replay else None,
        "sha256": digest({"context": context, "replay": replay}),
    }


def digest(value: Any) -> str:
    return hashlib.sha256(canonical(value).encode()).hexdigest()[:DIGEST_HEX]


def _row(case: str, arb: ArbiterService, outcome: TimedOutcome) -> dict[str, Any]:
    decision = outcome.decision.model_dump(mode="json")
    for field, value in CONSTANT_FIELDS.items():
        if field == "reasoner" and decision[field] != value:
            continue  # the arbiter's own NACK (a yielder asking before its directive applies) keeps its reasoner
        assert decision.pop(field) == value, field
    assert decision.pop("run_id") == case
    assert decision.pop("vehicle_id") == outcome.request.vehicle_id
    # the reasons are (nearly) the rationale's text again: kept as a digest, the rationale shows them
    verdict = decision["verdict"]
    verdict["reasons_sha256"] = digest(verdict.pop("reasons"))
    record, *yielders = [r for r, _ in arb.seal_all(outcome)]  # in decision order, as the node does
    row = {"case": case, "decision": decision, "audit": audit_fields(record), "record": record}
    if yielders:  # joint revision: each yielder's record (directive id, yield plan, rationale) as a digest
        row["yielders"] = [
            {"vehicle_id": r.vehicle_id, "request_id": r.request_id, "sha256": digest(r.model_dump(
                mode="json", include={"approved_plan", "effective_step", "rationale", "caused_by"}))}
            for r in yielders
        ]
    return row


BENCH_SPEED_MPS = 11.1111


def bench_case(name: str, n_plans: int, samples: int, seed: int) -> Iterator[dict[str, Any]]:
    """The workload of `mindcavs bench arbiter`'s compute part (copied, so the benchmark may change freely)."""
    vehicles = [
        {
            "vehicle_id": f"V{i}",
            "lane": 1 + i % 4,
            "x_m": 20.0 + 40.0 * (i // 4) + 7.0 * (i % 4),
            "speed_mps": BENCH_SPEED_MPS,
            "goal": "keep lane",
        }
        for i in range(n_plans)
    ]
    spec = ScenarioSpec.model_validate(
        {"name": name, "road": {"lanes_count": 4, "length_m": 20_000.0}, "vehicles": vehicles, "timeout_s": 600.0}
    )
    run = RunInfo(run_id=name, scenario=spec, mode="mind", seed=seed)
    arb = _arbiter(run)
    rng = np.random.default_rng(seed)
    arb.on_tick(
        Tick(
            run_id=name,
            step=1,
            sim_time_s=0.1,
            bsms=tuple(_bsm(v.vehicle_id, v.lane, v.x_m, v.speed_mps, 1) for v in spec.vehicles),
        )
    )
    for v in spec.vehicles:
        target = int(np.clip(v.lane + rng.choice([-1, 0, 0, 1]), 1, 4))
        active = ActivePlan(
            vehicle_id=v.vehicle_id,
            request_id=f"{v.vehicle_id}-0",
            plan=Plan(
                primitives=(
                    PlanPrimitive(target_lane=target, speed_mps=BENCH_SPEED_MPS, hold_s=2.5),
                    PlanPrimitive(target_lane=target, speed_mps=BENCH_SPEED_MPS, hold_s=5.0),
                )
            ),
            start_step=1,
            start_sim_time_s=0.1,
            start_x_m=v.x_m,
            start_lane=v.lane,
            start_speed_mps=v.speed_mps,
        )
        arb.restore(active, end_step=1 + 75)
    x_max = max(v.x_m for v in spec.vehicles)
    for i in range(samples):
        lane = int(rng.integers(1, 5))
        goal = int(rng.integers(1, 5))
        if goal == lane:
            goal = lane % 4 + 1
        step = 1 if goal > lane else -1
        lanes = list(range(lane + step, goal + step, step))
        x = float(rng.uniform(20.0, x_max))
        prims = [PlanPrimitive(target_lane=ln, speed_mps=BENCH_SPEED_MPS, hold_s=2.5) for ln in lanes]
        prims.append(PlanPrimitive(target_lane=lanes[-1], speed_mps=BENCH_SPEED_MPS, hold_s=2.0))
        the_plan = Plan(primitives=tuple(prims))
        request = IntentRequest(
            request_id=f"R-{i}",
            run_id=name,
            vehicle_id="R",
            step=0,
            sim_time_s=0.0,
            intent=Intent(goal="keep lane", maneuver="multi_lane_change", horizon_s=the_plan.duration_s),
            plan=the_plan,
            observation=Observation(
                vehicle_id="R",
                step=0,
                sim_time_s=0.0,
                x_m=x,
                y_m=(lane - 1) * 4.0,
                heading_rad=0.0,
                speed_mps=BENCH_SPEED_MPS,
                lane=lane,
                scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....",) * 4),
            ),
        )
        for outcome in arb.decide_iter([request], decided_step=1):
            yield _row(name, arb, outcome)
        arb.db.drop_vehicle("R")


CASES = (
    ("g-10", 10, 1, 12, 3, "mind", None),
    ("g-24", 24, 2, 12, 4, "mind", None),
    ("g-50", 50, 3, 14, 6, "mind", None),
    ("g-50b", 50, 4, 14, 6, "mind", None),
    ("g-200", 200, 5, 10, 8, "mind", None),
    ("g-fcfs", 40, 6, 10, 6, "fcfs", None),
    ("g-exit", 30, 7, 10, 4, "mind", 150.0),
    ("g-dense", 80, 8, 12, 8, "mind", None),
    ("g-sparse", 40, 9, 16, 4, "mind", None, (25.0, 90.0)),
    ("g-sparse-200", 200, 10, 10, 8, "mind", None, (25.0, 90.0)),
)


BENCH_CASES = (("b-10", 10, 12, 11), ("b-50", 50, 26, 12), ("b-200", 200, 26, 13))


def generate(with_records: bool = False) -> list[dict[str, Any]]:
    """Every golden decision, in order (`with_records`: each row also holds its sealed AuditRecord)."""
    out: list[dict[str, Any]] = []
    for case in CASES:
        out.extend(traffic_case(*case))
    for bench in BENCH_CASES:
        out.extend(bench_case(*bench))
    if not with_records:
        for row in out:
            del row["record"]
    return out


def write(path: Path = GOLDEN) -> int:
    rows = generate()
    path.parent.mkdir(exist_ok=True)
    path.write_text("".join(canonical(r) + "\n" for r in rows))
    return len(rows)


if __name__ == "__main__":
    sys.stdout.write(f"wrote {write()} decisions to {GOLDEN}\n")
