"""The runtime MARL policy: action mapping, observation encoding, loading the shipped weights, acting on S1."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from mindcavs_proto import BSM, ExitSpec, KeepLaneGoal, ReachLaneGoal, RoadSpec, TakeExitGoal, load_scenario
from vehicle_agent.domain.perception import observe
from vehicle_agent.marl_policy import (
    ACTIONS,
    DECISION_STEPS,
    DEFAULT_WEIGHTS,
    LANE_CHANGE_S,
    OBS_CLIP,
    OBS_SIZE,
    SPEED_STEP_MPS,
    GoalTarget,
    ManeuverController,
    MarlPolicy,
    encode_observation,
    load_network,
    sidecar_path,
)

KEEP, LEFT, RIGHT, FASTER, SLOWER = range(5)
ROAD = RoadSpec(lanes_count=4, lane_width_m=4.0, speed_limit_mps=13.8889)
ROAD_EXIT = RoadSpec(lanes_count=4, lane_width_m=4.0, speed_limit_mps=13.8889,
                     exit=ExitSpec(start_x_m=400.0, length_m=200.0))


def _bsm(vid: str, x_m: float, lane: int, speed_mps: float = 11.1111, step: int = 0) -> BSM:
    return BSM(vehicle_id=vid, step=step, sim_time_s=round(step * 0.1, 6), x_m=x_m, y_m=(lane - 1) * 4.0,
               speed_mps=speed_mps, heading_rad=0.0, lane=lane)


TO_LANE_4 = GoalTarget("reach_lane", 4)


def _controller(lane: int = 2, goal: GoalTarget = TO_LANE_4, road: RoadSpec = ROAD) -> ManeuverController:
    return ManeuverController(goal, lane, 11.1111, road)


def test_actions_are_the_five_maneuvers():
    assert ACTIONS == ("keep", "left", "right", "faster", "slower")


def test_keep_holds_both_targets():
    c = _controller()
    assert c.apply(KEEP, _bsm("V1", 50, 2), 0.0) == (2, pytest.approx(11.1111))


def test_left_and_right_target_the_neighbouring_lanes_of_the_reported_lane():
    assert _controller().apply(LEFT, _bsm("V1", 50, 2), 0.0)[0] == 1
    assert _controller().apply(RIGHT, _bsm("V1", 50, 2), 0.0)[0] == 3


def test_lane_changes_off_the_road_become_keep():
    assert _controller(1).apply(LEFT, _bsm("V1", 50, 1), 0.0)[0] == 1
    assert _controller(4, GoalTarget("reach_lane", 1)).apply(RIGHT, _bsm("V1", 50, 4), 0.0)[0] == 4


def test_exit_lane_is_enterable_only_beside_the_exit():
    goal = GoalTarget("take_exit", 5, 60.0)
    assert _controller(4, goal, ROAD_EXIT).apply(RIGHT, _bsm("V1", 380.0, 4), 0.0)[0] == 4
    assert _controller(4, goal, ROAD_EXIT).apply(RIGHT, _bsm("V1", 420.0, 4), 0.0)[0] == 5
    assert _controller(4, goal, ROAD_EXIT).apply(RIGHT, _bsm("V1", 599.0, 4), 0.0)[0] == 4


def test_a_new_lane_change_waits_for_the_previous_one():
    c = _controller(1)
    assert c.apply(RIGHT, _bsm("V1", 50, 1), 0.0)[0] == 2
    assert c.apply(RIGHT, _bsm("V1", 55, 2), 0.5)[0] == 2  # 0.5 s later: still changing, right is keep
    assert c.apply(RIGHT, _bsm("V1", 80, 2), LANE_CHANGE_S)[0] == 3


def test_faster_and_slower_step_the_target_speed_within_limits():
    c = _controller()
    assert c.apply(FASTER, _bsm("V1", 50, 2), 0.0)[1] == pytest.approx(11.1111 + SPEED_STEP_MPS)
    for _ in range(5):
        c.apply(FASTER, _bsm("V1", 50, 2), 0.0)
    assert c.target_speed_mps == pytest.approx(ROAD.speed_limit_mps)
    for _ in range(20):
        c.apply(SLOWER, _bsm("V1", 50, 2), 0.0)
    assert c.target_speed_mps == 0.0
    assert c.target_lane == 2


def test_a_reached_goal_holds_the_targets():
    c = _controller(4)
    assert c.apply(LEFT, _bsm("V1", 50, 4), 0.0) == (4, pytest.approx(11.1111))
    keep = _controller(2, GoalTarget("keep_lane", 2))  # keep_lane is always "satisfied" but still free to act
    assert keep.apply(LEFT, _bsm("V1", 50, 2), 0.0)[0] == 1


def test_unknown_action_is_an_error():
    with pytest.raises(ValueError, match="action"):
        _controller().apply(5, _bsm("V1", 50, 2), 0.0)


def test_goal_targets_resolve_like_the_conductor():
    assert GoalTarget.from_goal(ReachLaneGoal(lane="rightmost"), ROAD, 1) == GoalTarget("reach_lane", 4)
    assert GoalTarget.from_goal(KeepLaneGoal(), ROAD, 2) == GoalTarget("keep_lane", 2)
    exit_goal = GoalTarget.from_goal(TakeExitGoal(within_s=60.0), ROAD_EXIT, 1)
    assert exit_goal == GoalTarget("take_exit", 5, 60.0)
    assert exit_goal.satisfied(5, 59.0) and not exit_goal.satisfied(5, 61.0) and not exit_goal.satisfied(4, 1.0)


def test_encoding_is_fixed_size_clipped_and_independent_of_message_order():
    ego, a, b = _bsm("V1", 56, 1), _bsm("V2", 50, 2), _bsm("V3", 900, 3, speed_mps=40.0)
    goal = GoalTarget("reach_lane", 4)
    x = encode_observation(ego, [ego, a, b], ROAD, goal, 1, 11.1, 0.0)
    assert len(x) == OBS_SIZE and all(-OBS_CLIP <= f <= OBS_CLIP for f in x)
    assert x == encode_observation(ego, [b, a], ROAD, goal, 1, 11.1, 0.0)
    assert x != encode_observation(ego, [a], ROAD, goal, 1, 11.1, 0.0)


def test_shipped_weights_are_small_and_described():
    assert DEFAULT_WEIGHTS.stat().st_size < 1_000_000
    meta = json.loads(sidecar_path(DEFAULT_WEIGHTS).read_text())
    assert meta["observation"]["size"] == OBS_SIZE and meta["actions"] == list(ACTIONS)
    assert meta["decision_steps"] == DECISION_STEPS
    assert isinstance(meta["training"]["seed"], int) and meta["training"]["episodes"] > 0
    assert "final_mean_reward" in meta["training"]


def test_load_refuses_weights_trained_for_another_observation(tmp_path):
    weights = tmp_path / "p.pt"
    shutil.copy(DEFAULT_WEIGHTS, weights)
    meta = json.loads(sidecar_path(DEFAULT_WEIGHTS).read_text())
    meta["observation"]["size"] = OBS_SIZE + 1
    sidecar_path(weights).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="observation size"):
        load_network(weights)


def test_shipped_policy_acts_on_an_s1_observation_and_holds_between_decisions():
    scenario = load_scenario("S1")
    road = scenario.road
    v1 = scenario.vehicle("V1")
    policy = MarlPolicy.load(v1.goal)
    bsms = (_bsm("V1", 56.0, 1), _bsm("V2", 50.0, 2))
    lane, speed = policy.act(observe("V1", bsms, road, 0, 0.0), bsms, road)
    assert isinstance(lane, int) and 1 <= lane <= road.lanes_count
    assert isinstance(speed, float) and 0.0 <= speed <= road.speed_limit_mps
    moved = tuple(_bsm(b.vehicle_id, b.x_m + 1.1, b.lane, step=1) for b in bsms)
    assert policy.act(observe("V1", moved, road, 1, 0.1), moved, road) == (lane, speed)
    assert policy.decisions == 1


def test_seeded_exploration_is_reproducible():
    scenario = load_scenario("S1")
    net, _ = load_network()
    bsms = (_bsm("V1", 56.0, 1), _bsm("V2", 50.0, 2))
    runs = []
    for _ in range(2):
        policy = MarlPolicy(net, scenario.vehicle("V1").goal, epsilon=0.5, seed=3)
        out = []
        for k in range(0, 50, DECISION_STEPS):
            step_bsms = tuple(_bsm(b.vehicle_id, b.x_m + 1.1 * k, b.lane, step=k) for b in bsms)
            out.append(policy.act(observe("V1", step_bsms, scenario.road, k, k * 0.1), step_bsms, scenario.road))
        runs.append(out)
    assert runs[0] == runs[1]


def test_network_output_has_one_value_per_action():
    net, _ = load_network()
    assert net(torch.zeros(1, OBS_SIZE)).shape == (1, len(ACTIONS))
