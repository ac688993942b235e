"""Rules-based planner: direct lane sequences, speeds, horizons, optional gap opening and exits."""

from __future__ import annotations

import pytest
from mindcavs_proto import LANE_CHANGE_S as DYNAMICS_LANE_CHANGE_S
from mindcavs_proto import Constraints, KeepLaneGoal, ReachLaneGoal, TakeExitGoal
from vehicle_agent.domain.lanes import LANE_CHANGE_S
from vehicle_agent.domain.planner import (
    CRUISE_HOLD_S,
    PLAN_HOLD_LOOKAHEAD_S,
    goal_satisfied,
    predict_primitive_starts,
    propose,
)

RIGHTMOST = ReachLaneGoal(lane="rightmost")


def _changing(plan, start_lane):
    """The primitives that change lane, in order."""
    changing, current = [], start_lane
    for p in plan.primitives:
        if p.target_lane != current:
            changing.append(p)
            current = p.target_lane
    return changing


def _lane_changes(plan, start_lane):
    """Target lanes of the primitives that change lane, in order."""
    return [p.target_lane for p in _changing(plan, start_lane)]


def test_s1_plan_changes_one_lane_per_primitive_to_lane_4(mk):
    obs = mk.obs("V1", mk.s1())
    intent, plan = propose(RIGHTMOST, obs, mk.road4, Constraints(), "normal")
    assert _lane_changes(plan, 1) == [2, 3, 4]
    assert all(p.hold_s == LANE_CHANGE_S for p in _changing(plan, 1))
    assert plan.primitives[-1].target_lane == 4 and plan.primitives[-1].hold_s == CRUISE_HOLD_S
    assert intent.maneuver == "multi_lane_change"
    assert intent.horizon_s == pytest.approx(plan.duration_s)
    assert intent.goal == RIGHTMOST
    assert all(0 <= p.speed_mps <= mk.road4.speed_limit_mps for p in plan.primitives)


def test_proposals_are_direct_by_default_even_with_a_neighbour_alongside(mk):
    # MIND-CAVs leaves the conflict with V2 (6 m behind in Lane 2) to the arbiter: the plan states the goal
    obs = mk.obs("V1", mk.s1())
    _, plan = propose(RIGHTMOST, obs, mk.road4)
    assert [p.target_lane for p in plan.primitives] == [2, 3, 4, 4]
    assert [p.hold_s for p in plan.primitives] == [LANE_CHANGE_S] * 3 + [CRUISE_HOLD_S]
    assert all(p.speed_mps == pytest.approx(obs.speed_mps) for p in plan.primitives)
    _, v2_plan = propose(ReachLaneGoal(lane="leftmost"), mk.obs("V2", mk.s1()), mk.road4)
    assert [p.target_lane for p in v2_plan.primitives] == [1, 1]


def test_lane_change_primitives_use_the_shared_lane_change_time():
    assert LANE_CHANGE_S == DYNAMICS_LANE_CHANGE_S == 2.5


def test_with_open_gap_a_neighbour_alongside_makes_the_ego_speed_up_first(mk):
    # V2 is 6 m behind in Lane 2 (a 1 m bumper gap): changing right away would cut it off
    obs = mk.obs("V1", mk.s1())
    _, plan = propose(RIGHTMOST, obs, mk.road4, open_gap=True)
    first = plan.primitives[0]
    assert first.target_lane == 1
    assert first.speed_mps > obs.speed_mps + 1.0
    assert first.hold_s >= 1.0
    # when the change into Lane 2 starts, the ego is predicted well clear of V2 (constant speed)
    x_start, _ = predict_primitive_starts(plan, obs.x_m, obs.speed_mps, 3.0, 6.0, 0.1)[1]
    v2_x = 50.0 + obs.neighbours[0].speed_mps * first.hold_s
    assert x_start - v2_x - 5.0 >= 10.0


def test_free_road_plan_keeps_the_current_speed_and_starts_at_once(mk):
    obs = mk.obs("V1", [mk.bsm("V1", 56.0, 1, speed_mps=12.0)])
    _, plan = propose(RIGHTMOST, obs, mk.road4)
    assert [p.target_lane for p in plan.primitives] == [2, 3, 4, 4]
    assert all(p.speed_mps == pytest.approx(12.0) for p in plan.primitives)


def test_with_open_gap_a_neighbour_ahead_in_next_lane_makes_the_ego_drop_back(mk):
    # S2's V2: wants Lane 1 where V1 is 6 m ahead
    obs = mk.obs("V2", mk.s1())
    intent, plan = propose(ReachLaneGoal(lane="leftmost"), obs, mk.road4, open_gap=True)
    assert intent.maneuver == "lane_change_left"
    assert plan.primitives[0].target_lane == 2
    assert plan.primitives[0].speed_mps < obs.speed_mps - 1.0
    assert _lane_changes(plan, 2) == [1]


def test_speeds_respect_the_intent_constraint(mk):
    obs = mk.obs("V1", mk.s1())
    _, plan = propose(RIGHTMOST, obs, mk.road4, Constraints(max_speed_mps=12.0))
    assert max(p.speed_mps for p in plan.primitives) <= 12.0


def test_single_lane_change_maneuver(mk):
    obs = mk.obs("V1", [mk.bsm("V1", 56.0, 3)])
    intent, plan = propose(RIGHTMOST, obs, mk.road4)
    assert intent.maneuver == "lane_change_right"
    assert [p.target_lane for p in plan.primitives] == [4, 4]


def test_satisfied_goal_and_keep_lane_give_none(mk):
    obs = mk.obs("V1", [mk.bsm("V1", 56.0, 4)])
    assert goal_satisfied(RIGHTMOST, obs, mk.road4)
    assert propose(RIGHTMOST, obs, mk.road4) is None
    assert propose(ReachLaneGoal(lane=4), obs, mk.road4) is None
    assert propose(KeepLaneGoal(), mk.obs("V1", mk.s1()), mk.road4) is None
    assert not goal_satisfied(RIGHTMOST, mk.obs("V1", mk.s1()), mk.road4)


def test_exit_plan_ends_in_the_exit_lane_and_enters_it_only_beside_the_exit(mk):
    road = mk.road4_exit
    # Lane 1 close enough to the exit (x 400-600 m) that the wait in the rightmost lane fits one plan
    obs = mk.obs("V1", [mk.bsm("V1", 320.0, 1)], road)
    intent, plan = propose(TakeExitGoal(within_s=60.0), obs, road)
    assert intent.maneuver == "take_exit"
    assert plan.primitives[-1].target_lane == road.exit_lane
    assert _lane_changes(plan, 1) == [2, 3, 4, 5]
    assert len(plan.primitives) <= 16
    assert intent.horizon_s == pytest.approx(plan.duration_s)
    starts = predict_primitive_starts(plan, obs.x_m, obs.speed_mps, 3.0, 6.0, 0.1)
    exit_index = next(i for i, p in enumerate(plan.primitives) if p.target_lane == road.exit_lane)
    x_enter, _ = starts[exit_index]
    assert x_enter >= road.exit.start_x_m
    assert starts[exit_index + 1][0] <= road.exit.start_x_m + road.exit.length_m
    # the primitive before the exit change waits in the rightmost lane
    assert plan.primitives[exit_index - 1].target_lane == road.lanes_count
    # a deadline of 60 s is met: the exit change ends in time
    assert sum(p.hold_s for p in plan.primitives[: exit_index + 1]) <= 60.0


def test_a_far_exit_is_planned_in_stages(mk):
    road = mk.road4_exit
    obs = mk.obs("V1", mk.s1(), road)  # Lane 1 at x = 56 m: the exit is ~30 s away
    _, plan = propose(TakeExitGoal(within_s=60.0), obs, road)
    assert _lane_changes(plan, 1) == [2, 3, 4]  # to the rightmost lane now ...
    assert plan.primitives[-1].target_lane == road.lanes_count  # ... and wait there; the exit comes in a later plan
    assert plan.primitives[-1].hold_s == pytest.approx(PLAN_HOLD_LOOKAHEAD_S)


def test_exit_deadline_at_stake_holds_at_the_limit(mk):
    road = mk.road4_exit
    obs = mk.obs("V1", [mk.bsm("V1", 56.0, 4)], road)
    _, relaxed = propose(TakeExitGoal(), obs, road)
    _, hurried = propose(TakeExitGoal(within_s=30.0), obs, road)
    assert relaxed.primitives[0].speed_mps == pytest.approx(40 / 3.6)
    assert hurried.primitives[0].speed_mps == pytest.approx(road.speed_limit_mps)
    # both wait in the rightmost lane for at most one plan's lookahead (the exit is ~25-30 s away)
    assert [p.target_lane for p in (*relaxed.primitives, *hurried.primitives)] == [road.lanes_count] * 2


def test_exit_already_passed_gives_none(mk):
    road = mk.road4_exit
    obs = mk.obs("V1", [mk.bsm("V1", 590.0, 4)], road)
    assert propose(TakeExitGoal(), obs, road) is None


def test_already_in_the_exit_lane_is_satisfied(mk):
    road = mk.road4_exit
    obs = mk.obs("V1", [mk.bsm("V1", 450.0, 5)], road)
    assert goal_satisfied(TakeExitGoal(), obs, road)
    assert propose(TakeExitGoal(), obs, road) is None


def test_planning_is_deterministic(mk):
    obs = mk.obs("V1", mk.s1())
    assert propose(RIGHTMOST, obs, mk.road4) == propose(RIGHTMOST, obs, mk.road4)


def test_drivable_ramps_speeds_within_the_intent_acceleration():
    from mindcavs_proto import Plan, PlanPrimitive
    from vehicle_agent.domain.planner import drivable

    plan = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=13.84, hold_s=2.5),
                            PlanPrimitive(target_lane=2, speed_mps=13.84, hold_s=2.0)))
    ramp = drivable(plan, 0.0, Constraints(max_accel_mps2=3.0))
    assert [p.speed_mps for p in ramp.primitives] == pytest.approx([3.0 * 2.5 - 0.6, 7.5 - 0.6 + 3.0 * 2.0 - 0.6])
    assert [p.target_lane for p in ramp.primitives] == [2, 2] and [p.hold_s for p in ramp.primitives] == [2.5, 2.0]
    slowing = drivable(Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=0.0, hold_s=1.0),)), 13.0,
                       Constraints(max_decel_mps2=3.0))
    assert slowing.primitives[0].speed_mps == pytest.approx(13.0 - 2.4)
    assert drivable(plan, 13.84, Constraints()) is plan
