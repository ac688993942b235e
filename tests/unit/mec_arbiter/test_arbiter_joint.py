"""Joint revision: a requester blocked by a gap too short gets it when a neighbour yields; policy bounds; replay."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain import ArbiterLimits, JointPolicy, RulesReasoner, active_plan_occupancy, redecide
from mec_arbiter.journal import from_json, to_json
from mec_arbiter.service import ArbiterService
from mindcavs_proto import (
    BSM,
    Intent,
    IntentRequest,
    KeepLaneGoal,
    Observation,
    Plan,
    PlanPrimitive,
    ReachLaneGoal,
    RunInfo,
    ScenarioSpec,
    SceneGrid,
    Tick,
)

DT_S = 0.1
V_MPS = 11.1
SCENE = SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....E....",) * 4)
# V0 in lane 2 beside a gap 26.5 m long between V1 (ahead) and V2 (behind) in lane 1: two headways need 28.8 m
LAYOUT = (("V0", 2, 100.0), ("V1", 1, 113.3), ("V2", 1, 86.8))


def _spec() -> ScenarioSpec:
    return ScenarioSpec.model_validate(
        {
            "name": "J",
            "road": {"lanes_count": 4, "length_m": 20_000.0, "speed_limit_mps": 13.8889},
            "vehicles": [
                {"vehicle_id": v, "lane": lane, "x_m": x, "speed_mps": V_MPS, "goal": "keep lane"}
                for v, lane, x in LAYOUT
            ],
            "timeout_s": 600.0,
        }
    )


def _bsm(vid: str, lane: int, x: float, step: int) -> BSM:
    return BSM(
        vehicle_id=vid, step=step, sim_time_s=round(step * DT_S, 9), x_m=x + V_MPS * step * DT_S,
        y_m=(lane - 1) * 4.0, speed_mps=V_MPS, heading_rad=0.0, lane=lane,
    )


def _tick(arb: ArbiterService, step: int) -> None:
    arb.on_tick(Tick(run_id="j", step=step, sim_time_s=round(step * DT_S, 9),
                     bsms=tuple(_bsm(v, lane, x, step) for v, lane, x in LAYOUT)))


def _request(vid: str, step: int, plan: Plan, goal=None, priority: str = "normal") -> IntentRequest:
    lane, x = {v: (ln, x) for v, ln, x in LAYOUT}[vid]
    b = _bsm(vid, lane, x, step)
    obs = Observation(vehicle_id=vid, step=step, sim_time_s=b.sim_time_s, x_m=b.x_m, y_m=b.y_m, heading_rad=0.0,
                      speed_mps=V_MPS, lane=lane, scene=SCENE)
    return IntentRequest(
        request_id=f"j:{vid}:{step}", run_id="j", vehicle_id=vid, step=step, sim_time_s=b.sim_time_s,
        intent=Intent(goal=goal or ReachLaneGoal(lane=1), maneuver="lane_change_left", horizon_s=8.0,
                      priority_class=priority),
        plan=plan, observation=obs,
    )


CHANGE = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=V_MPS, hold_s=2.5),
                          PlanPrimitive(target_lane=1, speed_mps=V_MPS, hold_s=5.0)))
KEEP = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=V_MPS, hold_s=3.0),))


def _arbiter(policy: JointPolicy | None = None) -> ArbiterService:
    arb = ArbiterService("golden", RulesReasoner(), ArbiterLimits(), "golden", wall_clock=lambda: 0.0,
                         joint=policy or JointPolicy())
    arb.start_run(RunInfo(run_id="j", scenario=_spec(), mode="mind", seed=1))
    return arb


def _decide(arb: ArbiterService, step: int, *requests: IntentRequest):
    _tick(arb, step + 1)
    return [t for t in arb.decide_iter(list(requests), decided_step=step + 1)]


def test_without_joint_revision_the_requester_is_refused() -> None:
    (timed,) = _decide(_arbiter(JointPolicy(enabled=False)), 9, _request("V0", 9, CHANGE))
    assert timed.kind == "NACK"
    assert timed.outcome.directives == ()


def test_a_yield_of_the_vehicle_behind_gives_the_requester_its_gap() -> None:
    arb = _arbiter()
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    o = timed.outcome
    assert o.kind == "PLAN"
    assert o.approved is not None and o.approved.primitives[-1].target_lane == 1
    (directive,) = o.directives
    assert directive.vehicle_id == "V2"  # behind the gap: slowing opens it (V1 ahead could only close it)
    assert directive.caused_by_request_id == "j:V0:9" and directive.caused_by_vehicle_id == "V0"
    assert directive.effective_step == o.effective_step >= 9 + 2
    assert o.decision.directive_ids == (directive.directive_id,)
    assert "V2 yields" in o.decision.rationale and "asked to yield to V0" in directive.rationale
    prims = directive.approved_plan.primitives
    assert {p.target_lane for p in prims} == {1}  # holds its lane
    assert min(p.speed_mps for p in prims) < V_MPS and prims[-1].speed_mps == pytest.approx(V_MPS)
    in_d = arb.db.get("V2")
    assert in_d is not None and in_d.request_id == directive.directive_id
    assert in_d.start_step == directive.effective_step
    occ = active_plan_occupancy(in_d, DT_S, ArbiterLimits())
    assert float((-np.diff(occ.speed_mps) / DT_S).max()) <= 2.0 + 1e-9  # comfortable deceleration only
    assert arb.db.get("V0") is not None


def test_an_emergency_vehicle_is_never_asked_to_yield() -> None:
    arb = _arbiter()
    (first,) = _decide(arb, 5, _request("V2", 5, KEEP, goal=KeepLaneGoal(), priority="emergency"))
    assert first.kind == "ACK"
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    assert all(d.vehicle_id != "V2" for d in timed.outcome.directives)
    assert timed.kind == "NACK"


def test_a_vehicle_over_its_budget_is_not_asked() -> None:
    (timed,) = _decide(_arbiter(JointPolicy(budget=0)), 9, _request("V0", 9, CHANGE))
    assert timed.kind == "NACK" and timed.outcome.directives == ()


def test_a_vehicle_with_its_own_request_in_the_batch_is_not_asked() -> None:
    arb = _arbiter()
    outcomes = _decide(arb, 9, _request("V0", 9, CHANGE), _request("V2", 9, KEEP, goal=KeepLaneGoal()))
    assert all(d.vehicle_id != "V2" for t in outcomes for d in t.outcome.directives)


def test_the_yielder_may_not_ask_before_its_directive_takes_effect() -> None:
    arb = _arbiter()
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    (directive,) = timed.outcome.directives
    (own,) = _decide(arb, 11, _request("V2", 11, KEEP, goal=KeepLaneGoal()))
    assert own.kind == "NACK" and f"takes effect at step {directive.effective_step}" in own.decision.rationale
    assert arb.db.get("V2").request_id == directive.directive_id  # D still agrees with what V2 will do


def test_joint_revision_is_deterministic() -> None:
    runs = []
    for _ in range(2):
        (timed,) = _decide(_arbiter(), 9, _request("V0", 9, CHANGE))
        runs.append((timed.decision, timed.outcome.directives))
    assert runs[0] == runs[1]


def test_every_record_of_a_joint_revision_replays_to_its_decision() -> None:
    arb = _arbiter()
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    records = [record for record, _ in arb.seal_all(timed)]
    assert [r.vehicle_id for r in records] == ["V0", "V2"]
    requester, yielder = records
    assert requester.caused_by is None
    assert yielder.caused_by is not None and yielder.caused_by.request_id == "j:V0:9"
    assert yielder.request_id == timed.outcome.directives[0].directive_id
    assert yielder.approved_plan == timed.outcome.directives[0].approved_plan
    assert requester.replay is not None and requester.replay.joint is not None
    for record in records:
        again = redecide(record)
        assert again.kind == record.kind
        assert again.approved_plan == record.approved_plan
        assert again.effective_step == record.effective_step
        assert again.rationale == record.rationale
    assert redecide(requester).directive_ids == timed.decision.directive_ids


def test_a_record_without_joint_settings_replays_as_before() -> None:
    arb = _arbiter(JointPolicy(enabled=False))
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    record = arb.seal(timed)
    assert record.replay is not None and record.replay.joint is None
    assert "joint" not in record.replay.model_dump(mode="json")  # omitted: earlier records keep their hashes
    assert "caused_by" not in record.model_dump(mode="json")
    assert redecide(record).kind == "NACK"


def test_the_journal_restores_the_yield_plan() -> None:
    arb = _arbiter()
    (timed,) = _decide(arb, 9, _request("V0", 9, CHANGE))
    entry = from_json(to_json(timed.entry))
    assert entry == timed.entry and len(entry.yields) == 1
    restored = _arbiter()
    restored.apply(entry)
    assert restored.db.get("V2") == arb.db.get("V2")


def test_policy_round_trips_through_the_replay_dict() -> None:
    policy = JointPolicy(speed_drops_mps=(0.5, 1.5), slow_holds_s=(3.0,), budget=4, max_decel_mps2=1.5)
    assert JointPolicy.from_dict(policy.as_dict()) == policy
