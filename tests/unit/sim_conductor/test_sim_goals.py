"""Goal conditions on single telemetry frames for S1-S3."""

from __future__ import annotations

import pytest
from mindcavs_proto import TelemetryFrame, VehicleTelemetry, load_scenario
from sim_conductor.domain.goals import all_goals_satisfied, vehicle_goal_satisfied


def frame(**lanes: int) -> TelemetryFrame:
    return TelemetryFrame(
        step=0,
        sim_time_s=0.0,
        vehicles=tuple(
            VehicleTelemetry(vehicle_id=vid, x_m=50.0, y_m=4.0 * (lane - 1), speed_mps=11.0, lane=lane, heading_rad=0.0)
            for vid, lane in lanes.items()
        ),
    )


def test_s1_reach_rightmost_lane_and_keep_lane() -> None:
    s1 = load_scenario("S1")
    assert s1.target_vehicle_ids == ("V1",)
    assert vehicle_goal_satisfied(s1, "V1", frame(V1=4, V2=2))
    assert not vehicle_goal_satisfied(s1, "V1", frame(V1=3, V2=2))
    assert vehicle_goal_satisfied(s1, "V2", frame(V1=3, V2=1))  # keep_lane always holds
    assert all_goals_satisfied(s1, frame(V1=4, V2=3))
    assert not all_goals_satisfied(s1, frame(V1=1, V2=2))


def test_s2_needs_both_vehicles() -> None:
    s2 = load_scenario("S2")
    assert all_goals_satisfied(s2, frame(V1=4, V2=1))
    assert not all_goals_satisfied(s2, frame(V1=4, V2=2))
    assert not all_goals_satisfied(s2, frame(V1=3, V2=1))


def test_s3_exit_is_lane_5_and_lane_4_is_not_enough() -> None:
    s3 = load_scenario("S3")
    assert vehicle_goal_satisfied(s3, "V1", frame(V1=5, V2=2))
    assert not vehicle_goal_satisfied(s3, "V1", frame(V1=4, V2=2))
    assert all_goals_satisfied(s3, frame(V1=5, V2=2))


def test_missing_vehicle_has_not_reached_its_goal_and_unknown_id_is_an_error() -> None:
    s1 = load_scenario("S1")
    assert not vehicle_goal_satisfied(s1, "V1", frame(V2=2))
    assert vehicle_goal_satisfied(s1, "V2", frame(V1=1))
    with pytest.raises(KeyError):
        vehicle_goal_satisfied(s1, "V9", frame(V1=4))
