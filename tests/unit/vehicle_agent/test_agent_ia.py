"""Isolated Autonomy: greedy lane changes gated by a local gap check, speed from the shared governor."""

from __future__ import annotations

from mindcavs_proto import KeepLaneGoal, ReachLaneGoal, TakeExitGoal
from vehicle_agent.domain.ia import IsolatedAutonomyPolicy

RIGHTMOST = ReachLaneGoal(lane="rightmost")
CRUISE = 40 / 3.6


def test_changes_lane_when_the_target_lane_is_clear(mk):
    ia = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    lane, speed = ia.act(mk.obs("V1", [mk.bsm("V1", 56.0, 1)]))
    assert lane == 2
    assert speed == CRUISE
    assert ia.lane_changes == 1


def test_refuses_when_a_vehicle_is_alongside_in_the_target_lane(mk):
    ia = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    lane, _ = ia.act(mk.obs("V1", [mk.bsm("V1", 56.0, 1), mk.bsm("V2", 53.0, 2)]))
    assert lane == 1
    assert ia.lane_changes == 0


def test_a_vehicle_beside_in_another_lane_does_not_block(mk):
    ia = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    lane, _ = ia.act(mk.obs("V1", [mk.bsm("V1", 56.0, 1), mk.bsm("V3", 56.0, 3)]))
    assert lane == 2


def test_relative_speed_matters_for_the_rear_gap(mk):
    # 17 m bumper gap behind: enough at equal speed (10 m), not when the follower closes at 4 m/s over a 2.5 s change
    same = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    closing = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    assert same.act(mk.obs("V1", [mk.bsm("V1", 100.0, 1), mk.bsm("R", 78.0, 2)]))[0] == 2
    assert closing.act(mk.obs("V1", [mk.bsm("V1", 100.0, 1), mk.bsm("R", 78.0, 2, speed_mps=CRUISE + 4)]))[0] == 1


def test_blocked_from_behind_speeds_up_blocked_ahead_slows_down(mk):
    v1 = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    v2 = IsolatedAutonomyPolicy("V2", ReachLaneGoal(lane="leftmost"), mk.road4)
    lane1, speed1 = v1.act(mk.obs("V1", mk.s1()))
    lane2, speed2 = v2.act(mk.obs("V2", mk.s1()))
    assert (lane1, lane2) == (1, 2)
    assert speed1 > CRUISE + 1.0
    assert speed1 <= mk.road4.speed_limit_mps
    assert speed2 < CRUISE - 1.0


def test_exactly_level_neighbours_break_the_tie_by_id(mk):
    bsms = [mk.bsm("A", 100.0, 1), mk.bsm("B", 100.0, 2)]
    a = IsolatedAutonomyPolicy("A", RIGHTMOST, mk.road4)
    b = IsolatedAutonomyPolicy("B", ReachLaneGoal(lane=1), mk.road4)
    _, speed_a = a.act(mk.obs("A", bsms))
    _, speed_b = b.act(mk.obs("B", bsms))
    assert speed_a > CRUISE > speed_b


def test_a_started_change_is_held_until_it_settles_then_the_next_one_follows(mk):
    ia = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 56.0, 1)]))[0] == 2
    # 1 s later, across the line (reported in Lane 2), not settled yet: still Lane 2, no new change
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 67.0, 2, y_m=3.0, step=10)], step=10))[0] == 2
    # after LANE_CHANGE_S, in Lane 2: next lane
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 100.0, 2, step=40)], step=40))[0] == 3
    assert ia.lane_changes == 2


def test_aborts_when_the_target_lane_turns_unsafe_before_crossing(mk):
    ia = IsolatedAutonomyPolicy("V1", RIGHTMOST, mk.road4)
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 100.0, 1)]))[0] == 2
    intruder = mk.bsm("X", 97.0, 2, speed_mps=CRUISE + 3, step=2)
    lane, _ = ia.act(mk.obs("V1", [mk.bsm("V1", 102.0, 1, y_m=0.5, step=2), intruder], step=2))
    assert lane == 1
    assert ia.aborts == 1


def test_keep_lane_keeps_lane_and_cruise_speed(mk):
    ia = IsolatedAutonomyPolicy("V2", KeepLaneGoal(), mk.road4)
    assert ia.act(mk.obs("V2", mk.s1())) == (2, CRUISE)


def test_follows_a_slower_leader_through_the_governor(mk):
    ia = IsolatedAutonomyPolicy("V2", KeepLaneGoal(), mk.road4)
    _, speed = ia.act(mk.obs("V2", [mk.bsm("V2", 50.0, 2), mk.bsm("L", 62.0, 2, speed_mps=6.0)]))
    assert speed < 6.0


def test_exit_waits_in_the_rightmost_lane_until_beside_the_exit(mk):
    road = mk.road4_exit
    ia = IsolatedAutonomyPolicy("V1", TakeExitGoal(), road)
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 390.0, 4)], road))[0] == 4
    assert ia.act(mk.obs("V1", [mk.bsm("V1", 405.0, 4, step=1)], road, step=1))[0] == 5
