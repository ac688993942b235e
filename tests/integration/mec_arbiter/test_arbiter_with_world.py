"""The arbiter against the conductor's real World (highway-env), in-process: S2's direct plans are revised,
the approved plans execute without gap violations, and the occupancy model matches the world's motion.

The vehicles here are a minimal stand-in for the MIND agent (no governor, no safety filter): they propose
the direct plan (lane changes right away at the current speed), then execute exactly what was approved
from its effective step, keeping lane and speed until then; after a NACK they retry 1 s later.
"""

from __future__ import annotations

import math

import pytest
from mec_arbiter.domain import ArbiterLimits, RulesReasoner, plan_occupancy
from mec_arbiter.service import ArbiterService
from mindcavs_proto import (
    ActivePlan,
    Intent,
    IntentRequest,
    Observation,
    Plan,
    PlanPrimitive,
    RunInfo,
    ScenarioSpec,
    SceneGrid,
    Tick,
    load_scenario,
)

sim_world = pytest.importorskip("sim_conductor.domain.world")

D_SAFE_M = 5.0


def _direct_plan(lane: int, goal: int, speed: float) -> Plan:
    step = 1 if goal > lane else -1
    prims = [PlanPrimitive(target_lane=ln, speed_mps=speed, hold_s=2.5) for ln in range(lane + step, goal + step, step)]
    return Plan(primitives=(*prims, PlanPrimitive(target_lane=goal, speed_mps=speed, hold_s=2.0)))


def _executor_targets(plan: Plan, start_step: int, step: int, dt: float):
    acc, bound = 0.0, start_step
    for p in plan.primitives:
        acc += p.hold_s
        end = start_step + int(round(acc / dt + 1e-9))
        if bound <= step < end:
            return p.target_lane, p.speed_mps
        bound = end
    return None


def run_s2(seed: int, max_steps: int = 400):
    """Run S2 in the real World with the arbiter deciding; returns (decisions, min distance, violations, done, log)."""
    spec = load_scenario("S2")
    run = RunInfo(run_id=f"S2-mind-s{seed}", scenario=spec, mode="mind", seed=seed)
    world = sim_world.World(spec, seed=seed)
    arb = ArbiterService("mec-w", RulesReasoner(), ArbiterLimits(), "world-test", d_safe_from_scenario=True)
    goals = {v.vehicle_id: v.goal.target_lane(spec.road.lanes_count) for v in spec.vehicles}
    state = {
        v.vehicle_id: {"plan": None, "start": None, "pending": None, "retry": 0, "cruise": v.speed_mps}
        for v in spec.vehicles
    }
    decisions, frames, approved = [], [], []
    pending_batch: list[IntentRequest] = []
    done_step = None
    for step in range(max_steps):
        bsms = world.bsms()
        tick = Tick(
            run_id=run.run_id, step=step, sim_time_s=world.sim_time_s, bsms=bsms, run=run if step == 0 else None
        )
        if step == 0:
            arb.start_run(run)
        arb.on_tick(tick)
        if pending_batch:
            for d, _ in arb.decide_batch(pending_batch, decided_step=step):
                decisions.append(d)
                s = state[d.vehicle_id]
                s["pending"] = d
        pending_batch = []
        frames.append({b.vehicle_id: b for b in bsms})
        if all(b.lane == goals[b.vehicle_id] for b in bsms):
            done_step = step
            break
        for b in bsms:
            s = state[b.vehicle_id]
            d = s["pending"]
            if d is not None and step >= d.effective_step:
                s["pending"] = None
                if d.kind == "NACK":
                    s["retry"] = step + 10
                else:
                    s["plan"], s["start"] = d.approved_plan, d.effective_step
                    approved.append((b.vehicle_id, d.approved_plan, d.effective_step))
            targets = _executor_targets(s["plan"], s["start"], step, world.dt_s) if s["plan"] else None
            busy = (
                targets is not None
                or s["pending"] is not None
                or any(r.vehicle_id == b.vehicle_id for r in pending_batch)
            )
            if not busy and b.lane != goals[b.vehicle_id] and step >= s["retry"]:
                plan = _direct_plan(b.lane, goals[b.vehicle_id], s["cruise"])
                obs = Observation(
                    vehicle_id=b.vehicle_id,
                    step=step,
                    sim_time_s=b.sim_time_s,
                    x_m=b.x_m,
                    y_m=b.y_m,
                    heading_rad=b.heading_rad,
                    speed_mps=b.speed_mps,
                    lane=b.lane,
                    scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....",) * 4),
                )
                pending_batch.append(
                    IntentRequest(
                        request_id=f"{run.run_id}:{b.vehicle_id}:{step}",
                        run_id=run.run_id,
                        vehicle_id=b.vehicle_id,
                        step=step,
                        sim_time_s=b.sim_time_s,
                        intent=Intent(
                            goal=spec.vehicle(b.vehicle_id).goal,
                            maneuver="multi_lane_change",
                            horizon_s=plan.duration_s,
                        ),
                        plan=plan,
                        observation=obs,
                    )
                )
                s["pending"] = "sent"
            if s["pending"] == "sent" and not any(r.vehicle_id == b.vehicle_id for r in pending_batch):
                pass
            lane, speed = targets if targets is not None else (b.lane, s["cruise"])
            world.apply_control(b.vehicle_id, lane, speed)
        for r in pending_batch:
            state[r.vehicle_id]["pending"] = None  # replaced by the decision on the next step
        world.advance()
    min_dist, violations = math.inf, 0
    for f in frames:
        ids = sorted(f)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                dist = math.hypot(f[a].x_m - f[b].x_m, f[a].y_m - f[b].y_m)
                min_dist = min(min_dist, dist)
        if any(
            math.hypot(f[a].x_m - f[b].x_m, f[a].y_m - f[b].y_m) < D_SAFE_M
            for i, a in enumerate(ids)
            for b in ids[i + 1 :]
        ):
            violations += 1
    return decisions, min_dist, violations, done_step, frames, approved


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_s2_in_the_real_world_resolves_the_conflict_by_arbitration_without_gap_violations(seed):
    decisions, min_dist, violations, done_step, _, _ = run_s2(seed)
    assert any(d.kind in ("PLAN", "NACK") for d in decisions if d.decided_step == 1)
    assert done_step is not None, "both goals reached"
    assert violations == 0 and min_dist >= D_SAFE_M


def test_same_seed_gives_identical_decisions_in_the_world():
    a = [d.model_dump() for d in run_s2(1)[0]]
    b = [d.model_dump() for d in run_s2(1)[0]]
    assert a == b


def test_the_occupancy_model_tracks_the_worlds_motion():
    _, _, _, _, frames, approved = run_s2(0)
    for vid, plan, start in approved:
        b0 = frames[start][vid]
        occ = plan_occupancy(plan, b0.x_m, b0.lane, b0.speed_mps, b0.sim_time_s, 0.1)
        for i in range(len(occ)):
            step = start + i
            if step >= len(frames):
                break
            b = frames[step][vid]
            assert abs(b.x_m - occ.s_m[i]) < 0.15, (vid, step, b.x_m, occ.s_m[i])
            lanes = occ.lanes_at(i)
            assert b.lane in lanes, (vid, step, b.lane, lanes)
            assert occ.y_lo_m[i] - 0.2 <= b.y_m <= occ.y_hi_m[i] + 0.2, (vid, step, b.y_m)


def _one_vehicle_world(lane: int, speed_mps: float) -> sim_world.World:
    spec = ScenarioSpec.model_validate(
        {
            "name": "lane-change-lag",
            "road": {"lanes_count": 4, "speed_limit_mps": 13.8889},
            "timeout_s": 60.0,
            "vehicles": [{"vehicle_id": "R", "lane": lane, "x_m": 50.0, "speed_mps": speed_mps, "goal": "keep lane"}],
        }
    )
    return sim_world.World(spec, seed=0)


@pytest.mark.parametrize("speed_mps", [1.0, 2.0, 4.0, 8.0, 11.1, 13.9])
def test_a_lane_change_leaves_the_vehicle_behind_a_straight_one_by_the_modelled_amount_at_any_speed(speed_mps):
    """The occupancy model's lane-change loss (7.7 m^2/s / v, at most 2 m) against the world: the same vehicle
    driven straight and through a lane change at constant target speed. Below ~4 m/s the world's heading limit
    caps the loss (about 2.1 m at 1 m/s), where 7.7 / v would say 7.7 m."""
    straight, changing = _one_vehicle_world(3, speed_mps), _one_vehicle_world(3, speed_mps)
    for _ in range(80):
        straight.apply_control("R", 3, speed_mps)
        changing.apply_control("R", 4, speed_mps)
        straight.advance()
        changing.advance()
    lag_m = straight.bsms()[0].x_m - changing.bsms()[0].x_m
    modelled_m = min(7.7 / speed_mps, 2.0)
    assert abs(lag_m - modelled_m) < 0.4, (lag_m, modelled_m)
    assert lag_m <= 2.2


def test_the_property_tests_yield_counterexample_keeps_its_distance_in_the_real_world():
    """The decision the no-conflict property once flagged (a yielder passing the requester while it changes
    lanes after a slow phase, at 4.99 m by a checker whose lane-change lag was extrapolated below the speeds it
    was measured at), executed in the world: requester, yielder and the committed plan's vehicle keep 5 m."""
    spec = ScenarioSpec.model_validate(
        {
            "name": "yield-counterexample",
            "road": {"lanes_count": 4, "speed_limit_mps": 13.8889},
            "timeout_s": 60.0,
            "vehicles": [
                {"vehicle_id": "P0", "lane": 4, "x_m": 84.0, "speed_mps": 8.0, "goal": "keep lane"},
                {"vehicle_id": "R", "lane": 3, "x_m": 77.0, "speed_mps": 11.0, "goal": "keep lane"},
                {"vehicle_id": "S0", "lane": 2, "x_m": 40.0, "speed_mps": 12.0, "goal": "keep lane"},
            ],
        }
    )
    run = RunInfo(run_id="yield-cx", scenario=spec, mode="mind", seed=0)
    world = sim_world.World(spec, seed=0)
    # decided as it was found, by an arbiter without the revision floor (its slow phase is under half of R's speed;
    # with the floor the same request is NACKed): the world must still keep 5 m if such a decision is executed
    arb = ArbiterService("mec-w", RulesReasoner(), ArbiterLimits(revision_floor_share=0.0), "world-test")
    arb.start_run(run)
    committed = {"P0": (Plan(primitives=(PlanPrimitive(target_lane=4, speed_mps=8.0, hold_s=1.0),)), 0)}
    cruise = {b.vehicle_id: (b.lane, b.speed_mps) for b in world.bsms()}
    own = Plan(primitives=(PlanPrimitive(target_lane=4, speed_mps=6.0, hold_s=1.0),))
    frames = []
    for step in range(160):
        bsms = world.bsms()
        frames.append(bsms)
        arb.on_tick(
            Tick(run_id=run.run_id, step=step, sim_time_s=world.sim_time_s, bsms=bsms, run=run if step == 0 else None)
        )
        if step == 0:
            arb.db.add(
                ActivePlan(
                    vehicle_id="P0",
                    request_id="P0-r",
                    plan=committed["P0"][0],
                    start_step=0,
                    start_sim_time_s=0.0,
                    start_x_m=84.0,
                    start_lane=4,
                    start_speed_mps=8.0,
                )
            )
            r = next(b for b in bsms if b.vehicle_id == "R")
            obs = Observation(
                vehicle_id="R",
                step=0,
                sim_time_s=0.0,
                x_m=r.x_m,
                y_m=r.y_m,
                heading_rad=0.0,
                speed_mps=r.speed_mps,
                lane=r.lane,
                scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....",) * 4),
            )
            request = IntentRequest(
                request_id="R-0",
                run_id=run.run_id,
                vehicle_id="R",
                step=0,
                sim_time_s=0.0,
                intent=Intent(
                    goal="keep lane",
                    maneuver="adjust_speed",
                    horizon_s=own.duration_s,
                    constraints={"max_accel_mps2": 6.0, "max_decel_mps2": 6.0},
                ),
                plan=own,
                observation=obs,
            )
        if step == 1:
            ((decision, _),) = arb.decide_batch([request], decided_step=1)
            assert decision.kind == "PLAN" and decision.directive_ids, decision  # a joint revision, as it was found
            committed["R"] = (decision.approved_plan, decision.effective_step)
            for active in arb.db.snapshot():
                if active.request_id in decision.directive_ids:
                    committed[active.vehicle_id] = (active.plan, active.start_step)
        for b in bsms:
            plan, start = committed.get(b.vehicle_id, (None, 0))
            targets = _executor_targets(plan, start, step, world.dt_s) if plan is not None and step >= start else None
            if targets is None and plan is not None and step >= start:
                cruise[b.vehicle_id] = (plan.primitives[-1].target_lane, plan.primitives[-1].speed_mps)
            world.apply_control(b.vehicle_id, *(targets or cruise[b.vehicle_id]))
        world.advance()
    closest_m = min(
        math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for f in frames for i, a in enumerate(f) for b in f[i + 1 :]
    )
    assert closest_m >= D_SAFE_M, closest_m
