"""Property tests: no approved plan (ACK or PLAN) conflicts with D or the predicted traffic, by brute force.

The checker below is written independently of the arbiter's occupancy and validator code: it simulates
every vehicle with the world's controller at its own 20 Hz substep (a = clip((v* - v)/0.6, +-6), forward
Euler), tracks lane changes as "both lanes for LANE_CHANGE_S" and checks every substep with the
thresholds WITHOUT the arbiter's model margin: same lane |ds| >= d_safe, same-lane centre distance >=
length + headway x follower speed, Euclidean centre distance (closest lateral point) >= d_safe.
A lane change's curved path leaves the vehicle 7.7 m^2/s / v behind a straight-driving model, and never more
than 2.1 m (below ~4 m/s the world's heading limit takes over; measured in the world, docs/arbitration.md and
tests/integration/mec_arbiter/test_arbiter_with_world.py); the checker applies that measured lag too, or it
would flag a gap the world keeps.
"""

from __future__ import annotations

import math

from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from mec_arbiter.domain import ArbiterLimits, JointPolicy, RulesReasoner
from mec_arbiter.service import ArbiterService
from mindcavs_proto import LANE_CHANGE_S, ActivePlan, Plan, PlanPrimitive, RoadSpec, RunInfo, ScenarioSpec

DT, H, TAU, A_MAX, W = 0.1, 0.05, 0.6, 6.0, 4.0
PATH_LAG_M2PS, PATH_LAG_MAX_M, PATH_LAG_TAU_S = 7.7, 2.1, 0.3  # measured in the world for 4 m lanes
D_SAFE, LENGTH, HEADWAY = 5.0, 5.0, 0.8
ROAD = RoadSpec(lanes_count=4, speed_limit_mps=13.8889)
SPEC = ScenarioSpec.model_validate(
    {
        "name": "prop",
        "road": ROAD.model_dump(),
        "timeout_s": 60.0,
        "vehicles": [{"vehicle_id": "R", "lane": 1, "x_m": 0.0, "speed_mps": 10.0, "goal": "keep lane"}],
    }
)


def simulate(plan: Plan | None, x: float, lane: int, v: float, t0: float, t_end: float):
    """Substep samples (t, x, v, lane_lo, lane_hi) from t0 to t_end; constant speed outside the plan."""
    out = []
    # lane-change intervals, sequential, in absolute time
    changes = []
    if plan is not None:
        heading, t, free = lane, t0, t0
        for p in plan.primitives:
            if p.target_lane != heading:
                begin = max(t, free)
                changes.append((begin, begin + LANE_CHANGE_S, heading, p.target_lane))
                heading, free = p.target_lane, begin + LANE_CHANGE_S
            t += p.hold_s
    bounds = []
    if plan is not None:
        acc = t0
        for p in plan.primitives:
            bounds.append((round(acc / DT), round((acc + p.hold_s) / DT), p.speed_mps))
            acc += p.hold_s
    n = int(round((t_end - t0) / H))
    # the controller tracks the plan until its last primitive and its last lane change are over; after
    # that the prediction goes on at constant speed
    active_until = max([b1 for _, b1, _ in bounds] + [round(end / DT) for _, end, _, _ in changes] + [0])
    speed_at_change: dict[float, float] = {}
    for k in range(n + 1):
        t = t0 + k * H
        step = math.floor(t / DT + 1e-9)
        cur = lane
        for _begin, end, _a, b in changes:
            if t >= end - 1e-9:
                cur = b
        lo = hi = cur
        for begin, end, a, b in changes:
            if begin - 1e-9 <= t < end - 1e-9:
                lo, hi = min(a, b), max(a, b)
        lag = 0.0
        for begin, _end, _a, _b in changes:
            if t >= begin - 1e-9:
                v_begin = speed_at_change.setdefault(begin, v)
                lag += min(PATH_LAG_M2PS / max(v_begin, 1.0), PATH_LAG_MAX_M) * (
                    1.0 - math.exp(-(t - begin) / PATH_LAG_TAU_S)
                )
        out.append((t, x - lag, v, lo, hi))
        a = 0.0
        if plan is not None and step < active_until:
            target = next((s for b0, b1, s in bounds if b0 <= step < b1), bounds[-1][2])
            a = min(A_MAX, max(-A_MAX, (target - v) / TAU))
        x += v * H
        v += a * H
    return out


def _covered_s(plan: Plan, lane: int) -> float:
    """How long an approved plan is the vehicle's commitment: its duration, or until its last lane change ends."""
    t = free = 0.0
    for p in plan.primitives:
        if p.target_lane != lane:
            free = max(t, free) + LANE_CHANGE_S
            lane = p.target_lane
        t += p.hold_s
    return max(t, free)


def held_behind(other, own, limits: ArbiterLimits):
    """A connected vehicle without a plan one lane over behind the requester, as its safety filter drives it:
    never closer behind than the Euclidean distance with the arbiter's margin while the requester keeps at
    least the side-follow share of the speed limit (constant speed otherwise)."""
    keep = limits.d_safe_m + limits.position_margin_m
    out = []
    for (t, x2, v2, lo2, hi2), (_, x1, v1, lo1, hi1) in zip(other, own, strict=False):
        dy = max(0.0, (lo2 - hi1) * W, (lo1 - hi2) * W)
        if dy < keep and v1 >= limits.side_follow_min_share * ROAD.speed_limit_mps:
            x2 = min(x2, x1 - math.sqrt(keep**2 - dy**2))
        out.append((t, x2, v2, lo2, hi2))
    return out


def violations(own, other):
    bad = []
    for (t, x1, v1, lo1, hi1), (_, x2, v2, lo2, hi2) in zip(own, other, strict=False):
        dx = abs(x2 - x1)
        dy = max(0.0, (lo2 - 1) * W - (hi1 - 1) * W, (lo1 - 1) * W - (hi2 - 1) * W)
        shared = lo1 <= hi2 and lo2 <= hi1
        follower_v = v1 if x2 > x1 else v2
        if math.hypot(dx, dy) < D_SAFE - 1e-6:
            bad.append((t, "euclidean", dx, dy))
        if shared and dx < max(D_SAFE, LENGTH + HEADWAY * follower_v) - 1e-6:
            bad.append((t, "lane", dx, follower_v))
    return bad


speeds = st.floats(min_value=6.0, max_value=13.5)
holds = st.sampled_from([1.0, 2.0, 2.5, 3.0])


@st.composite
def plans(draw, lane):
    prims, cur = [], lane
    for _ in range(draw(st.integers(1, 4))):
        nxt = min(4, max(1, cur + draw(st.sampled_from([-1, 0, 0, 1]))))
        prims.append(PlanPrimitive(target_lane=nxt, speed_mps=draw(speeds), hold_s=draw(holds)))
        cur = nxt
    return Plan(primitives=tuple(prims))


@st.composite
def worlds(draw):
    actives, states = [], []
    for i in range(draw(st.integers(0, 4))):
        lane = draw(st.integers(1, 4))
        actives.append((f"P{i}", lane, draw(st.floats(40.0, 160.0)), draw(speeds), draw(plans(lane))))
    for i in range(draw(st.integers(0, 3))):
        states.append((f"S{i}", draw(st.integers(1, 4)), draw(st.floats(40.0, 160.0)), draw(speeds)))
    lane = draw(st.integers(1, 4))
    own = (lane, draw(st.floats(60.0, 140.0)), draw(speeds), draw(plans(lane)))
    return actives, states, own


def over_worlds(test):
    """Run a property over 600 derandomized `worlds()` (the build fixture is the same for every example)."""
    return settings(
        max_examples=600,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much],
        derandomize=True,
    )(given(worlds())(test))


def _approved_in(build, world):
    """The arbiter's approval of the requester's plan in `world` (D and the others' BSMs at step 1), as
    (decision, plan start time, requester x at that time); None for a NACK."""
    actives, states, (lane, x, v, plan) = world
    arb = ArbiterService("mec-p", RulesReasoner(), ArbiterLimits(), "prop")
    arb.start_run(RunInfo(run_id="r1", scenario=SPEC, mode="mind", seed=0))
    bsms = [build.bsm("R", lane, x, v, step=1)] + [build.bsm(i, ln, sx, sv, step=1) for i, ln, sx, sv in states]
    arb.on_tick(build.tick(1, tuple(bsms), run_id="r1"))
    for vid, alane, ax, av, aplan in actives:
        arb.db.add(_active(vid, aplan, ax, alane, av))
    req = build.request("R", plan, lane, x, v, step=0, horizon_s=plan.duration_s, max_accel_mps2=6.0)
    ((decision, _),) = arb.decide_batch([req], decided_step=1)
    event(decision.kind + (" with a yield" if decision.directive_ids else ""))
    if decision.kind == "NACK":
        return None
    t0 = decision.effective_step * DT
    # joint revision: the vehicles asked to yield drive their yield plans (in D) from the same step
    yields = {a.vehicle_id: a for a in arb.db.snapshot() if a.request_id in decision.directive_ids}
    return decision, t0, x + v * (t0 - 0.1), yields  # the requester at constant speed from its BSM until it starts


def _active(vehicle_id: str, plan: Plan, x_m: float, lane: int, speed_mps: float) -> ActivePlan:
    """`plan` approved for `vehicle_id` from step 1 (t = 0.1 s) at that state."""
    return ActivePlan(
        vehicle_id=vehicle_id,
        request_id=f"{vehicle_id}-r",
        plan=plan,
        start_step=1,
        start_sim_time_s=0.1,
        start_x_m=x_m,
        start_lane=lane,
        start_speed_mps=speed_mps,
    )


@over_worlds
def test_no_approved_plan_conflicts_with_d_or_predicted_traffic(build, world):
    actives, states, (lane, _x, v, _plan) = world
    if (approval := _approved_in(build, world)) is None:
        return
    decision, t0, x0, yields = approval
    approved = decision.approved_plan
    t_end = t0 + _covered_s(approved, lane)
    own = simulate(approved, x0, lane, v, t0, t_end)
    others = {}
    for vid, alane, ax, av, aplan in actives:
        full = simulate(aplan, ax, alane, av, 0.1, t_end + 30.0)
        others[vid] = [s for s in full if s[0] >= t0 - 1e-9][: len(own)]
    limits = ArbiterLimits()
    for vid, slane, sx, sv in states:
        others[vid] = simulate(None, sx + sv * (t0 - 0.1), slane, sv, t0, t_end)
        if abs(slane - lane) == 1 and sx <= _x - limits.side_follow_lead_m:
            others[vid] = held_behind(others[vid], own, limits)
    for vid, y in yields.items():
        assert abs(y.start_sim_time_s - t0) < 1e-9
        others[vid] = simulate(y.plan, y.start_x_m, y.start_lane, y.start_speed_mps, t0, t_end)
    # only worlds where nobody is already too close to the requester in its current lane at the start
    start_own = [(t0, x0, v, lane, lane)]
    assume(all(not violations(start_own, traj[:1]) for traj in others.values()))
    for vid, traj in others.items():
        bad = violations(own, traj)
        assert not bad, f"{decision.kind} {approved} conflicts with {vid}: {bad[:3]}"


# Found by the property above (hypothesis draws constants from the loaded local modules, so which examples it
# tries depends on what else was imported): a joint revision whose yielder, back at its speed, passes the
# requester in the next lane while the requester changes lanes after a slow phase. The checker then took
# 7.7 / v of lag at 1.72 m/s (4.5 m, the world's is 2 m: its heading limit) and said 4.99 m; the world keeps
# 5.5 m (tests/integration/mec_arbiter/test_arbiter_with_world.py). Kept as a fixed example.
YIELDER_PASSES_MID_CHANGE = (
    [("P0", 4, 84.0, 8.0, Plan(primitives=(PlanPrimitive(target_lane=4, speed_mps=8.0, hold_s=1.0),)))],
    [("S0", 2, 40.0, 12.0)],
    (3, 77.0, 11.0, Plan(primitives=(PlanPrimitive(target_lane=4, speed_mps=6.0, hold_s=1.0),))),
)


@settings(max_examples=1, database=None, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(world=st.just(YIELDER_PASSES_MID_CHANGE))
def test_a_yielder_passing_a_requester_that_changes_lanes_after_a_slow_phase(build, world):
    test_no_approved_plan_conflicts_with_d_or_predicted_traffic.hypothesis.inner_test(build, world)


@over_worlds
def test_no_approval_leaves_a_committed_plan_running_into_the_requester_after_its_plan(build, world):
    """A plan in D is executed as approved (no car following): after the new plan ends, the requester goes on
    at its final speed in its final lane, and that continuation must not conflict with any plan of D that is
    still running. (The requester is governed again by then; the committed plan is not.)"""
    actives, _states, (lane, _x, v, _plan) = world
    if (approval := _approved_in(build, world)) is None:
        return
    decision, t0, x0, yields = approval
    assume(not yields)  # a yielder's committed plan is replaced by its yield (the test above covers those)
    approved = decision.approved_plan
    plan_end = t0 + _covered_s(approved, lane)
    committed = {vid: 0.1 + _covered_s(aplan, alane) for vid, alane, _ax, _av, aplan in actives}
    t_end = max([plan_end, *committed.values()])
    assume(t_end > plan_end + DT)  # some plan of D runs on after the requester's
    own = simulate(approved, x0, lane, v, t0, t_end)  # constant speed once the plan is over
    for vid, alane, ax, av, aplan in actives:
        if committed[vid] <= plan_end:
            continue
        traj = [s for s in simulate(aplan, ax, alane, av, 0.1, t_end + 30.0) if s[0] >= t0 - 1e-9]
        # only the part after the requester's plan and while the committed plan still runs
        tail = [(a, b) for a, b in zip(own, traj, strict=False) if plan_end - 1e-9 <= a[0] <= committed[vid] + 1e-9]
        lane_after = tail[0][0][3] if tail else lane
        if tail and tail[0][1][1] > tail[0][0][1] and all(b[3] == b[4] == lane_after for _, b in tail):
            continue  # it leads in the requester's lane throughout: following it is the requester's governor's job
        start_bad = violations([own[0]], traj[:1])
        assume(not start_bad)
        bad = violations([a for a, _ in tail], [b for _, b in tail])
        assert not bad, f"{decision.kind} {approved} leaves the committed plan of {vid} conflicting: {bad[:3]}"


def test_a_long_committed_plan_far_behind_is_seen_and_keeps_the_continuation_clear(build):
    """R slows to 5 m/s for 2 s; P's plan, 600 m behind at 13.8 m/s for 100 s, reaches R's continuation after
    ~68 s: far outside the window a 2 s plan is looked at over, so only the committed-plan rule finds it."""
    # without joint revision: otherwise P would be asked to yield, and the rule under test would not decide it
    arb = ArbiterService("mec-p", RulesReasoner(), ArbiterLimits(), "prop", joint=JointPolicy(enabled=False))
    arb.start_run(RunInfo(run_id="r1", scenario=SPEC, mode="mind", seed=0))
    bsms = (build.bsm("R", 1, 0.0, 10.0, step=1), build.bsm("P", 1, -600.0, 13.8, step=1))
    arb.on_tick(build.tick(1, bsms, run_id="r1"))
    long_plan = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=13.8, hold_s=100.0),))
    arb.db.add(_active("P", long_plan, -600.0, 1, 13.8))
    slow = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=5.0, hold_s=2.0),))
    req = build.request("R", slow, 1, 0.0, 10.0, step=0, horizon_s=2.0, max_accel_mps2=6.0)
    ((decision, record),) = arb.decide_batch([req], decided_step=1)
    assert "P" in {p.vehicle_id for p in record.context}  # in the record: replay sees it too
    assert decision.kind != "ACK"
    assert "P" in decision.verdict.conflicts_with and "after this plan ends" in decision.rationale
