"""Geometry of recordings: lane numbering, road lines, vehicle outlines, plan occupancy paths, distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mindcavs_proto import LANE_CHANGE_S, MAX_ACCEL_MPS2, Plan, PlanPrimitive, load_scenario
from rerun_bridge.geometry import (
    dashed,
    lane_center_y,
    min_pair_distance,
    plan_path,
    road_lines,
    vehicle_outline,
)

DT_S = 0.1


def test_lane_one_is_leftmost_at_y_zero_and_lanes_grow_rightwards():
    road = load_scenario("S1").road
    assert lane_center_y(1, road) == 0.0
    assert [lane_center_y(n, road) for n in (2, 3, 4)] == [4.0, 8.0, 12.0]


def test_road_lines_label_every_lane_with_paper_numbers():
    road = load_scenario("S1").road
    lines = road_lines(road)
    first = dict(zip(lines.labels[:4], lines.label_positions[:4], strict=True))
    assert list(first) == ["Lane 1", "Lane 2", "Lane 3", "Lane 4"]
    assert [y for _, y in first.values()] == [0.0, 4.0, 8.0, 12.0]
    # Two solid edges half a lane outside the outer lane centres, no exit lane.
    assert sorted({p[1] for edge in lines.edges for p in edge}) == [-2.0, 14.0]
    assert lines.exit_lines == [] and lines.exit_label_position is None


def test_s3_road_has_the_exit_lane_as_lane_five_beside_lane_four():
    road = load_scenario("S3").road
    lines = road_lines(road)
    assert lines.exit_lines
    x, y = lines.exit_label_position
    assert y == lane_center_y(5, road) == 16.0
    assert road.exit.start_x_m <= x <= road.exit.start_x_m + road.exit.length_m
    # The rightmost edge is interrupted where the exit lane opens.
    bottom_edges = [e for e in lines.edges if e[0][1] == 14.0]
    assert len(bottom_edges) == 2
    assert bottom_edges[0][1][0] == road.exit.start_x_m


def test_dashes_cover_the_line_with_gaps():
    dashes = dashed((0.0, 0.0), (20.0, 0.0), 3.0, 2.0)
    assert [d[0][0] for d in dashes] == [0.0, 5.0, 10.0, 15.0]
    assert all(d[1][0] - d[0][0] == pytest.approx(3.0) for d in dashes)


def test_vehicle_outline_is_a_closed_box_rotated_by_heading():
    box = vehicle_outline(10.0, 4.0, 0.0, 5.0, 2.0)
    assert box[0] == box[-1] and len(box) == 5
    assert {round(x, 6) for x, _ in box} == {7.5, 12.5} and {round(y, 6) for _, y in box} == {3.0, 5.0}
    turned = vehicle_outline(0.0, 0.0, math.pi / 2, 5.0, 2.0)
    assert {round(abs(x), 6) for x, _ in turned} == {1.0} and {round(abs(y), 6) for _, y in turned} == {2.5}


def _plan(*prims: tuple[int, float, float]) -> Plan:
    return Plan(primitives=tuple(PlanPrimitive(target_lane=ln, speed_mps=v, hold_s=h) for ln, v, h in prims))


def test_plan_path_changes_one_lane_per_lane_change_time():
    road = load_scenario("S1").road
    path = plan_path(_plan((2, 10.0, 2.5), (3, 10.0, 2.5)), start_time_s=1.0, start_x_m=0.0, start_lane=1,
                     start_speed_mps=10.0, road=road, dt_s=DT_S)
    steps = int(round(LANE_CHANGE_S / DT_S))
    assert path.t0_s == 1.0
    assert path.y_m[0] == 0.0
    assert path.y_m[steps // 2] == pytest.approx(4.0 * (steps // 2) / steps)  # linearly across to Lane 2
    assert path.y_m[steps] == pytest.approx(4.0)
    assert path.y_m[-1] == pytest.approx(8.0)
    assert path.end_time_s == pytest.approx(1.0 + 2 * LANE_CHANGE_S)
    # Constant speed: x grows by v * t.
    assert path.x_m[-1] == pytest.approx(10.0 * 2 * LANE_CHANGE_S)


def test_plan_path_speed_ramps_at_the_acceleration_bound_then_holds():
    road = load_scenario("S1").road
    path = plan_path(_plan((1, 16.0, 3.0)), start_time_s=0.0, start_x_m=0.0, start_lane=1, start_speed_mps=10.0,
                     road=road, dt_s=DT_S)
    ramp_s = (16.0 - 10.0) / MAX_ACCEL_MPS2  # 1 s to reach 16 m/s
    expected = 10.0 * ramp_s + 0.5 * MAX_ACCEL_MPS2 * ramp_s**2 + 16.0 * (3.0 - ramp_s)
    assert path.x_m[-1] == pytest.approx(expected, rel=1e-6)
    assert np.all(path.y_m == 0.0)


def test_plan_path_keeps_lane_and_speed_until_the_plan_takes_effect():
    road = load_scenario("S1").road
    path = plan_path(_plan((2, 10.0, 2.5)), start_time_s=0.5, start_x_m=100.0, start_lane=1, start_speed_mps=10.0,
                     road=road, dt_s=DT_S, begin_time_s=1.5)
    wait = 10  # 1.0 s of waiting at 0.1 s
    assert np.all(path.y_m[: wait + 1] == 0.0)
    assert path.x_m[wait] == pytest.approx(110.0)
    assert path.y_m[-1] == pytest.approx(4.0)
    assert path.end_time_s == pytest.approx(1.5 + 2.5)


def test_plan_path_dashes_alternate_along_the_path():
    road = load_scenario("S1").road
    path = plan_path(_plan((1, 10.0, 5.0)), start_time_s=0.0, start_x_m=0.0, start_lane=1, start_speed_mps=10.0,
                     road=road, dt_s=DT_S)
    dashes = path.dashes(dash_m=2.0, gap_m=2.0)
    assert len(dashes) == pytest.approx(50 / 4, abs=1)
    assert all(len(d) >= 2 for d in dashes)
    assert all(d[-1][0] - d[0][0] <= 2.0 + 1e-9 for d in dashes)


def test_min_pair_distance_is_euclidean_between_centres():
    assert min_pair_distance([(0.0, 0.0)]) is None
    assert min_pair_distance([(0.0, 0.0), (3.0, 4.0), (30.0, 0.0)]) == pytest.approx(5.0)


def test_region_lines_cross_every_lane_at_each_boundary_with_the_overlap_either_side():
    from mindcavs_proto import RegionsSpec, RoadSpec
    from rerun_bridge.geometry import region_lines

    road = RoadSpec(lanes_count=3, lane_width_m=4.0)
    lines = region_lines(road, RegionsSpec(names=("a", "b", "c"), boundaries_m=(100.0, 300.0), overlap_m=25.0))
    assert lines.boundaries == [[(100.0, -2.0), (100.0, 10.0)], [(300.0, -2.0), (300.0, 10.0)]]
    assert [edge[0][0] for edge in lines.overlap_edges] == [75.0, 125.0, 275.0, 325.0]
    assert lines.labels == ["MEC region a", "MEC region b", "MEC region c"]
    assert [p[0] for p in lines.label_positions] == [5.0, 105.0, 305.0]
