"""Arbiter core: plan revision (S2's opposing lane changes), utility ranking, NACK naming blockers, FCFS order."""

from __future__ import annotations

import pytest
from mec_arbiter.domain import ArbiterLimits, RulesReasoner, check, revise, start_state
from mec_arbiter.domain.revision import GAP_MAX_CANDIDATES, generate
from mindcavs_proto import Intent, IntentRequest, Observation, Plan, PlanPrimitive, RunInfo, SceneGrid, load_scenario

V = 11.1111


def _s2_requests(build, spec):
    """The direct plans a MIND agent proposes at step 0 of S2: change lanes right away at the current speed."""
    requests = []
    for v in spec.vehicles:
        goal = v.goal.target_lane(spec.road.lanes_count)
        step = 1 if goal > v.lane else -1
        lanes = list(range(v.lane + step, goal + step, step))
        prims = [PlanPrimitive(target_lane=lane, speed_mps=v.speed_mps, hold_s=2.5) for lane in lanes]
        plan = Plan(primitives=(*prims, PlanPrimitive(target_lane=goal, speed_mps=v.speed_mps, hold_s=2.0)))
        b = build.bsm(v.vehicle_id, v.lane, v.x_m, v.speed_mps)
        obs = Observation(
            vehicle_id=v.vehicle_id,
            step=0,
            sim_time_s=0.0,
            x_m=b.x_m,
            y_m=b.y_m,
            heading_rad=0.0,
            speed_mps=b.speed_mps,
            lane=b.lane,
            scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....",) * 4),
        )
        requests.append(
            IntentRequest(
                request_id=f"S2:{v.vehicle_id}:0",
                run_id="r1",
                vehicle_id=v.vehicle_id,
                step=0,
                sim_time_s=0.0,
                intent=Intent(goal=v.goal, maneuver="multi_lane_change", horizon_s=plan.duration_s),
                plan=plan,
                observation=obs,
            )
        )
    bsms = tuple(
        build.bsm(v.vehicle_id, v.lane, v.x_m, v.speed_mps, step=1).model_copy(
            update={"x_m": v.x_m + v.speed_mps * 0.1}
        )
        for v in spec.vehicles
    )
    return requests, bsms


def _decide_s2(build, order, seed=0, mode="mind"):
    spec = load_scenario("S2")
    run = RunInfo(run_id="r1", scenario=spec, mode=mode, seed=seed)
    requests, bsms = _s2_requests(build, spec)
    arb = build.arbiter(run=run)
    arb.on_tick(build.tick(1, bsms))
    batch = requests if order == "as_listed" else list(reversed(requests))
    return arb, [d for d, _ in arb.decide_batch(batch, decided_step=1)]


@pytest.mark.parametrize("order", ["as_listed", "reversed"])
def test_s2_direct_plans_are_revised_and_the_result_does_not_depend_on_input_order(build, order):
    arb, decisions = _decide_s2(build, order)
    assert [d.vehicle_id for d in decisions] == ["V1", "V2"]  # same submission time: vehicle id decides
    assert all(d.kind in ("PLAN", "NACK") for d in decisions)
    assert any(d.kind == "PLAN" for d in decisions)
    _, other = _decide_s2(build, "reversed" if order == "as_listed" else "as_listed")
    assert [d.model_dump() for d in decisions] == [d.model_dump() for d in other]


def test_s2_revisions_keep_both_goals_and_the_plans_in_d_are_mutually_safe(build):
    arb, (d1, d2) = _decide_s2(build, "as_listed")
    assert d1.kind == "PLAN" and d2.kind == "PLAN"
    assert d1.approved_plan.primitives[-1].target_lane == 4 and d2.approved_plan.primitives[-1].target_lane == 1
    assert "headway 6.0 m" in d1.rationale  # why V1's direct plan could not go as proposed
    # V1, first in priority, opens the gap by speeding up; V2 waits for V1 to clear lane 1.
    assert d1.approved_plan.primitives[0].target_lane == 1 and d1.approved_plan.primitives[0].speed_mps > V
    assert d2.approved_plan.primitives[0].target_lane == 2
    assert len(arb.db) == 2


def test_same_seed_gives_identical_decisions(build):
    _, a = _decide_s2(build, "as_listed", seed=3)
    _, b = _decide_s2(build, "as_listed", seed=3)
    assert [d.model_dump() for d in a] == [d.model_dump() for d in b]


def test_no_passing_revision_is_a_nack_naming_the_blocking_vehicles(build):
    # V1 in lane 2 boxed in: V2 level in lane 1 and V3 level in lane 3 (8 m to either side is fine now),
    # it asks for lane 1. Nothing within 6 s of delay or +-4 m/s opens a gap beside V2 in the 12 s horizon.
    bsms = (build.bsm("V1", 2, 100.0), build.bsm("V2", 1, 100.0), build.bsm("V4", 1, 85.0), build.bsm("V5", 1, 115.0))
    req = build.request("V1", build.plan((1, V, 2.5), (1, V, 2.0)), lane=2, x_m=100.0, horizon_s=4.5)
    arb = build.arbiter(bsms=bsms)
    ((decision, record),) = arb.decide_batch([req], decided_step=1)
    assert decision.kind == "NACK"
    assert "no revision among" in decision.rationale and "conflicts with V2" in decision.rationale
    assert "V2" in decision.verdict.conflicts_with
    assert record.verdict == decision.verdict and arb.db.rejections[-1].request_id == req.request_id


def test_malformed_plans_are_not_repaired(build):
    req = build.request("V1", build.plan((3, V, 6.0)), lane=1, x_m=100.0)
    ((decision, _),) = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),)).decide_batch([req], decided_step=1)
    assert decision.kind == "NACK" and "more than one lane at once" in decision.rationale


def test_lower_priority_vehicle_is_revised_around_the_approved_plan(build):
    # V9's plan is approved and in D; V1 (earlier submission, but decided later) must not disturb it.
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("V9", 2, 106.0))
    v9 = build.active("V9", build.plan((2, V, 10.0)), lane=2, x_m=106.0, start_step=1)
    arb = build.arbiter(bsms=bsms)
    arb.db.add(v9)
    req = build.request("V1", build.plan((2, V, 2.5), (2, V, 2.0)), lane=1, x_m=100.0)
    ((decision, _),) = arb.decide_batch([req], decided_step=1)
    assert decision.kind == "PLAN", decision.rationale
    assert "the approved plan of V9" in decision.rationale
    assert arb.db.get("V9") == v9  # untouched
    ctx = arb.context(decision.decided_step, decision.effective_step)
    assert check(req, ctx, arb.limits, decision.approved_plan, revised=True).verdict.ok


def test_candidates_are_bounded_and_deterministic(build):
    req = build.request("V1", build.plan((2, V, 2.5), (3, V, 2.5), (4, V, 2.5), (4, V, 2.0)), lane=1, x_m=100.0)
    ctx = build.context(bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 2, 94.0)), effective_step=8)
    start = start_state(req, ctx)
    first = [c.primitives for c in generate(req, start, ctx)]
    assert first == [c.primitives for c in generate(req, start, ctx)]
    families = {c.family for c in generate(req, start, ctx)}
    assert {"delay", "split", "partial"} <= families and any(f.startswith("speed") for f in families)
    result = revise(req, ctx, ArbiterLimits(), max_candidates=3)
    # the blind variants within their budget; gap-aligned ones (made when none of those fits) within theirs
    blind = [f for f in result.finalists if f.candidate.family != "gap"]
    assert result.tried <= 3 + GAP_MAX_CANDIDATES and len(blind) <= 3
    again = revise(req, ctx, ArbiterLimits(), max_candidates=3)
    assert again.best.plan == result.best.plan and again.tried == result.tried


def test_rules_reasoner_in_fcfs_context_does_not_revise(build):
    req = build.request("V1", build.plan((2, V, 2.5), (2, V, 2.0)), lane=1, x_m=56.0)
    ctx = build.context(bsms=(build.bsm("V1", 1, 56.0), build.bsm("V2", 2, 50.0)), effective_step=4)
    from dataclasses import replace

    proposal = RulesReasoner().propose(req, replace(ctx, allow_revision=False), ArbiterLimits())
    assert proposal.kind == "NACK" and "FCFS: no revision" in proposal.rationale
    assert RulesReasoner().propose(req, replace(ctx, revision_effective_step=8), ArbiterLimits()).kind == "PLAN"


def test_fcfs_arrival_order_is_a_seeded_permutation(build):
    spec = load_scenario("S1")
    reqs = [build.request(f"V{i}", build.plan((1, V, 2.0)), lane=1 + i % 4, x_m=100.0 + 40 * i) for i in range(8)]

    def order(seed, step):
        arb = build.arbiter(run=RunInfo(run_id="r1", scenario=spec, mode="fcfs", seed=seed))
        return [r.vehicle_id for r in arb.order(reqs, step)]

    assert (
        order(0, 1)
        == order(0, 1)
        == [
            r.vehicle_id
            for r in build.arbiter(run=RunInfo(run_id="r1", scenario=spec, mode="fcfs", seed=0)).order(
                list(reversed(reqs)), 1
            )
        ]
    )
    assert len({tuple(order(s, 1)) for s in range(6)}) > 1  # the seed matters
    assert len({tuple(order(0, k)) for k in range(1, 7)}) > 1  # and so does the step
    prio = build.arbiter(run=RunInfo(run_id="r1", scenario=spec, mode="mind", seed=0)).order(reqs, 1)
    assert [r.vehicle_id for r in prio] == sorted(r.vehicle_id for r in reqs)
