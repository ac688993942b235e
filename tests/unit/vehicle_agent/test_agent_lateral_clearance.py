"""Lateral clearance: vehicles that keep their lane move apart sideways when level with one another, and the safety
filter lets a vehicle pass one in the next lane once their centres are d_safe apart sideways.

The closed loops run the conductor's real world (highway-env's steering, with the control's lateral offset)."""

from __future__ import annotations

import math

import pytest
from mindcavs_proto import ScenarioSpec, load_scenario
from sim_conductor.domain.world import World
from vehicle_agent.domain.perception import observe
from vehicle_agent.domain.safety_filter import DEFAULT_FILTER, FilterParams, SafetyFilter

CRUISE = 40 / 3.6
SHIFT_M = DEFAULT_FILTER.clearance_shift_m


def _two_lane_world(ahead_speed_mps: float, gap_m: float = 12.0) -> World:
    """S1's road with E in Lane 1 and N `gap_m` ahead of it in Lane 2 (no goals)."""
    data = load_scenario("S1").model_dump()
    data["vehicles"] = [
        {"vehicle_id": "E", "lane": 1, "x_m": 50.0, "speed_mps": CRUISE, "goal": {"kind": "keep_lane"}},
        {"vehicle_id": "N", "lane": 2, "x_m": 50.0 + gap_m, "speed_mps": ahead_speed_mps,
         "goal": {"kind": "keep_lane"}},
    ]
    data["timeout_s"] = 40.0
    return World(ScenarioSpec.model_validate(data))


def _drive(world: World, desired: dict[str, float], params: FilterParams, steps: int):
    """Each vehicle asks for its desired speed in its lane through its own filter (and its lateral offset), the
    world steps; returns the smallest centre distance and the largest |lateral offset| seen."""
    road = world.scenario.road
    filters = {vid: SafetyFilter(road, params) for vid in desired}
    closest, widest = math.inf, 0.0
    for _ in range(steps):
        bsms = world.bsms()
        for vid, speed in desired.items():
            obs = observe(vid, bsms, road, world.step, world.sim_time_s)
            lane, safe, _info = filters[vid].filter(obs, obs.lane, speed)
            world.apply_control(vid, lane, safe, lateral_offset_m=filters[vid].lateral_offset(obs, lane))
        world.advance()
        e, n = world.bsms()
        closest = min(closest, math.hypot(e.x_m - n.x_m, e.y_m - n.y_m))
        widest = max(widest, abs(e.y_m - 0.0), abs(n.y_m - 4.0))
    return closest, widest


def test_a_faster_vehicle_passes_a_slightly_slower_one_in_the_next_lane_without_coming_within_d_safe():
    # N drives 1 m/s below E's wish: before lateral clearance E settled in a side row behind it for good (the
    # Euclidean d_safe of 5 m is more than the 4 m between lane centres); now both move 0.7 m apart and E passes
    world = _two_lane_world(CRUISE - 1.0)
    closest, widest = _drive(world, {"E": CRUISE, "N": CRUISE - 1.0}, DEFAULT_FILTER, steps=300)
    e, n = world.bsms()
    assert e.x_m > n.x_m + 10.0  # passed
    assert closest >= DEFAULT_FILTER.d_safe_m
    assert widest == pytest.approx(SHIFT_M, abs=0.02)  # never more than the shift: the bodies stay in their lanes
    assert (e.lane, n.lane) == (1, 2)
    # once apart again both are back on their centre lines
    assert abs(e.y_m) < 0.05 and abs(n.y_m - 4.0) < 0.05


def test_without_lateral_clearance_the_faster_vehicle_stays_behind():
    world = _two_lane_world(CRUISE - 1.0)
    closest, widest = _drive(world, {"E": CRUISE, "N": CRUISE - 1.0},
                             FilterParams(clearance_shift_m=0.0), steps=300)
    e, n = world.bsms()
    assert e.x_m < n.x_m and closest >= DEFAULT_FILTER.d_safe_m and widest < 1e-6


def test_the_offset_points_away_from_a_vehicle_one_lane_over_that_is_or_soon_will_be_level(mk):
    flt = SafetyFilter(mk.road4)
    road = mk.road4
    # ego in Lane 2 (y = 4): a car in Lane 3 (toward +y) level with it -> move toward -y, and the mirror case
    level_right = mk.obs("E", [mk.bsm("E", 0.0, 2), mk.bsm("N", 1.0, 3)], road)
    assert flt.lateral_offset(level_right, 2) == pytest.approx(-SHIFT_M)
    level_left = mk.obs("E", [mk.bsm("E", 0.0, 2), mk.bsm("N", -2.0, 1)], road)
    assert flt.lateral_offset(level_left, 2) == pytest.approx(SHIFT_M)
    # ahead at the same speed beyond the Euclidean zone: nothing; closing on it at 3 m/s, it is within 2 s: move
    zone_m = math.sqrt((DEFAULT_FILTER.d_safe_m + DEFAULT_FILTER.margin_m) ** 2 - 4.0**2)
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), mk.bsm("N", zone_m + 1.0, 3)], road), 2) == 0.0
    closing = mk.obs("E", [mk.bsm("E", 0.0, 2, CRUISE), mk.bsm("N", zone_m + 5.0, 3, CRUISE - 3.0)], road)
    assert flt.lateral_offset(closing, 2) == pytest.approx(-SHIFT_M)
    # the same car two lanes over, or in the ego's own lane: nothing
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), mk.bsm("N", 1.0, 4)], road), 2) == 0.0
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), mk.bsm("N", 8.0, 2)], road), 2) == 0.0
    # while changing lanes the ego steers for the new lane's centre
    assert flt.lateral_offset(level_right, 1) == 0.0
    # switched off
    assert SafetyFilter(road, FilterParams(clearance_shift_m=0.0)).lateral_offset(level_right, 2) == 0.0


def test_between_two_vehicles_it_stays_centred_unless_already_moved_away_from_one(mk):
    flt = SafetyFilter(mk.road4)
    road = mk.road4
    both = [mk.bsm("L", 1.0, 1), mk.bsm("R", -1.0, 3)]
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), *both], road), 2) == 0.0
    # already 0.7 m toward Lane 3, away from L that it is passing: R arriving does not pull it back level with L
    moved = mk.obs("E", [mk.bsm("E", 0.0, 2, y_m=4.0 + SHIFT_M), *both], road)
    assert flt.lateral_offset(moved, 2) == pytest.approx(SHIFT_M)


def test_a_shift_is_held_a_little_longer_than_it_is_started(mk):
    flt = SafetyFilter(mk.road4)
    zone_m = math.sqrt((DEFAULT_FILTER.d_safe_m + DEFAULT_FILTER.margin_m) ** 2 - 4.0**2)
    dx = zone_m + DEFAULT_FILTER.clearance_release_m / 2  # beyond the start window, inside the release window
    centred = mk.obs("E", [mk.bsm("E", 0.0, 1), mk.bsm("N", -dx, 2)])
    assert flt.lateral_offset(centred, 1) == 0.0
    moved = mk.obs("E", [mk.bsm("E", 0.0, 1, y_m=-SHIFT_M), mk.bsm("N", -dx, 2)])
    assert flt.lateral_offset(moved, 1) == pytest.approx(-SHIFT_M)


def test_a_side_vehicle_d_safe_away_sideways_is_passed_and_one_closer_is_not(mk):
    flt = SafetyFilter(mk.road4)
    apart = 4.0 + 2 * SHIFT_M  # both moved apart
    ahead = mk.bsm("N", 3.0, 2, CRUISE - 1.0, y_m=-SHIFT_M + apart)
    _, speed, info = flt.filter(mk.obs("E", [mk.bsm("E", 0.0, 1, y_m=-SHIFT_M), ahead]), 1, CRUISE)
    assert speed == CRUISE and info.leaders == 0 and info.side_holder is None
    # only one of them moved (the other boxed in, or not connected): 4.7 m, not enough
    half = mk.bsm("N", 3.0, 2, CRUISE - 1.0, y_m=4.0)
    flt.reset()
    _, speed, info = flt.filter(mk.obs("E", [mk.bsm("E", 0.0, 1, y_m=-SHIFT_M), half]), 1, CRUISE)
    assert speed < CRUISE


def test_it_drifts_toward_a_lane_only_where_a_lane_change_could_begin(mk):
    # Moving sideways toward a lane is how a change into it begins (and what the lane-aware metric reads as one), so
    # the ego in Lane 2, level with N in Lane 1, moves toward Lane 3 only with room there
    flt = SafetyFilter(mk.road4)
    road = mk.road4
    level = mk.bsm("N", 1.0, 1)
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), level], road), 2) == pytest.approx(SHIFT_M)
    close_in_lane_3 = mk.bsm("C", 9.0, 3)  # 4 m bumper to bumper
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), level, close_in_lane_3], road), 2) == 0.0
    signalling = mk.bsm("S", 9.0, 4).model_copy(update={"turn_signal": -1})  # about to change into Lane 3
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), level, signalling], road), 2) == 0.0
    ending_change = mk.bsm("X", 9.0, 4, y_m=11.2).model_copy(update={"heading_rad": 0.2})  # its body sweeps Lane 3
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), level, ending_change], road), 2) == 0.0
    far = mk.bsm("F", 30.0, 3)
    assert flt.lateral_offset(mk.obs("E", [mk.bsm("E", 0.0, 2), level, far], road), 2) == pytest.approx(SHIFT_M)
    # half-way there and still moving: it stops where it is (back to the centre would close the gap of a pass under
    # way); once there it stays (no longer moving sideways)
    moving = mk.bsm("E", 0.0, 2, y_m=4.4).model_copy(update={"heading_rad": 0.03})
    assert flt.lateral_offset(mk.obs("E", [moving, level, close_in_lane_3], road), 2) == pytest.approx(0.4)
    arrived = mk.bsm("E", 0.0, 2, y_m=4.0 + SHIFT_M)
    assert flt.lateral_offset(mk.obs("E", [arrived, level, close_in_lane_3], road), 2) == pytest.approx(SHIFT_M)
