"""Traffic metrics on hand-built telemetry: each one triggered, and not triggered, by a frame built for it."""

from __future__ import annotations

import math

import pytest
from mindcavs_proto import ScenarioSpec, TelemetryFrame, VehicleTelemetry
from sim_conductor.domain.metrics import (
    compute_metrics,
    crashed_vehicles,
    goal_reach_rate,
    lane_conflict_frames,
    lane_conflicts,
    mean_delay_s,
    mean_speed_mps,
    mean_vehicle_completion_time_s,
    occupied_lanes,
    standstill_vehicle_s,
    summarize,
    vehicle_completion_times_s,
)

DT_S = 0.1


def spec(*, background: tuple[str, ...] = ("H1",), timeout_s: float = 10.0) -> ScenarioSpec:
    """Four lanes; V1 wants lane 3, V2 wants lane 1, V3 keeps its lane; H* are background traffic."""
    vehicles = [
        {"vehicle_id": "V1", "lane": 1, "x_m": 0.0, "speed_mps": 10.0, "goal": "move to lane 3"},
        {"vehicle_id": "V2", "lane": 2, "x_m": 0.0, "speed_mps": 10.0, "goal": "move to lane 1"},
        {"vehicle_id": "V3", "lane": 3, "x_m": 0.0, "speed_mps": 20.0, "goal": "keep lane"},
    ] + [{"vehicle_id": h, "lane": 4, "x_m": 0.0, "speed_mps": 10.0, "goal": "keep lane", "connected": False}
         for h in background]
    return ScenarioSpec.model_validate({"name": "t", "timeout_s": timeout_s, "road": {"lanes_count": 4},
                                        "vehicles": vehicles})


def car(vid: str, x_m: float, lane: int, speed_mps: float = 10.0, *, y_m: float | None = None,
        heading_rad: float = 0.0, crashed: bool = False) -> VehicleTelemetry:
    return VehicleTelemetry(vehicle_id=vid, x_m=x_m, y_m=(lane - 1) * 4.0 if y_m is None else y_m,
                            speed_mps=speed_mps, lane=lane, heading_rad=heading_rad, connected=vid[0] != "H",
                            crashed=crashed)


def frame(step: int, *vehicles: VehicleTelemetry) -> TelemetryFrame:
    return TelemetryFrame(step=step, sim_time_s=round(step * DT_S, 6), vehicles=vehicles)


# --- goals -------------------------------------------------------------------------------------------------------


def test_goal_reach_and_completion_are_per_target_vehicle() -> None:
    s = spec()
    # V1 reaches lane 3 at step 20 (2.0 s after the first frame at step 0); V2 never reaches lane 1
    frames = [frame(k, car("V1", 100 + k, 1 if k < 20 else 3), car("V2", 200, 2), car("V3", 300, 3),
                    car("H1", 400, 4)) for k in range(50)]
    assert vehicle_completion_times_s(s, frames) == {"V1": 2.0, "V2": None}
    assert goal_reach_rate(s, frames) == 0.5
    assert mean_vehicle_completion_time_s(s, frames) == pytest.approx((2.0 + 10.0) / 2)  # timeout for V2
    m = compute_metrics(s, frames)
    assert not m.completed and m.goal_reach_rate == 0.5


def test_every_target_at_its_goal_gives_rate_one_and_a_goal_after_the_timeout_does_not_count() -> None:
    s = spec(timeout_s=3.0)
    frames = [frame(k, car("V1", 100, 3 if k >= 10 else 1), car("V2", 200, 1 if k >= 40 else 2), car("V3", 300, 3))
              for k in range(50)]
    assert vehicle_completion_times_s(s, frames) == {"V1": 1.0, "V2": None}  # V2 at 4.0 s > timeout 3.0 s
    late = spec(timeout_s=5.0)
    assert goal_reach_rate(late, frames) == 1.0
    assert mean_vehicle_completion_time_s(late, frames) == pytest.approx(2.5)


# --- speed, delay, standstill --------------------------------------------------------------------------------------


def test_mean_speed_is_over_connected_samples_and_background_apart() -> None:
    frames = [frame(0, car("V1", 0, 1, 10.0), car("V2", 50, 2, 20.0), car("H1", 0, 4, 1.0)),
              frame(1, car("V1", 1, 1, 12.0), car("V2", 52, 2, 18.0), car("H1", 0.1, 4, 3.0))]
    assert mean_speed_mps(frames) == 15.0
    assert mean_speed_mps(frames, connected=False) == 2.0
    assert mean_speed_mps([frame(0, car("H1", 0, 4))]) is None


def test_delay_is_time_lost_against_each_vehicles_free_flow_speed() -> None:
    s = spec()
    # 10 s of frames: V1 (free flow 10 m/s) covers 50 m -> 5 s lost; V2 (10 m/s) covers 150 m -> 5 s gained;
    # V3 (free flow: the limit) covers as much as the limit allows -> none. H1 is background and does not count.
    limit_mps = s.road.speed_limit_mps
    frames = [frame(k, car("V1", 5.0 * k * DT_S, 1), car("V2", 15.0 * k * DT_S, 2),
                    car("V3", limit_mps * k * DT_S, 3), car("H1", 0.0, 4)) for k in range(101)]
    assert mean_delay_s(s, frames) == pytest.approx((5.0 - 5.0 + 0.0) / 3, abs=1e-3)
    assert mean_delay_s(s, frames[:51]) == pytest.approx((2.5 - 2.5 + 0.0) / 3, abs=1e-3)
    cruising = [frame(k, car("V1", 10.0 * k * DT_S, 1), car("V2", 10.0 * k * DT_S, 2),
                      car("V3", limit_mps * k * DT_S, 3)) for k in range(101)]
    assert mean_delay_s(s, cruising) == pytest.approx(0.0, abs=1e-3)
    stopped = [frame(k, car("V1", 0.0, 1), car("V2", 0.0, 2), car("V3", 0.0, 3)) for k in range(101)]
    assert mean_delay_s(s, stopped) == pytest.approx(10.0)


def test_free_flow_is_capped_at_the_speed_limit() -> None:
    s = spec()  # V3 starts at 20 m/s, above the 13.89 m/s limit
    frames = [frame(k, car("V3", 20.0 * k * DT_S, 3, 20.0)) for k in range(101)]
    assert mean_delay_s(s, frames) == pytest.approx(10.0 - 200.0 / s.road.speed_limit_mps, abs=1e-3)


def test_standstill_counts_connected_vehicle_seconds_under_2_mps() -> None:
    s = spec()
    frames = [frame(k, car("V1", 0, 1, 1.9 if k < 15 else 2.0), car("V2", 50, 2, 0.0 if k < 5 else 10.0),
                    car("H1", 0, 4, 0.0)) for k in range(30)]
    assert standstill_vehicle_s(s, frames) == pytest.approx(1.5 + 0.5)  # H1 stands all the time: not counted
    assert standstill_vehicle_s(s, [frame(k, car("V1", 0, 1, 2.0)) for k in range(30)]) == 0.0


# --- collisions -----------------------------------------------------------------------------------------------------


def test_collisions_count_crashed_vehicles_once_each() -> None:
    frames = [frame(0, car("V1", 0, 1), car("H1", 4, 1)),
              frame(1, car("V1", 1, 1, crashed=True), car("H1", 4.5, 1, crashed=True)),
              frame(2, car("V1", 1, 1, crashed=True), car("H1", 4.5, 1, crashed=True))]
    assert crashed_vehicles(frames) == 2
    assert crashed_vehicles(frames[:1]) == 0


# --- lane-aware conflicts -------------------------------------------------------------------------------------------


def test_same_lane_gap_below_d_safe_is_a_conflict_and_side_by_side_is_not() -> None:
    s = spec()
    close = frame(0, car("V1", 100.0, 1), car("V2", 109.9, 1))  # bumper gap 4.9 m < 5 m
    assert lane_conflicts(s, close) == [("V1", "V2")]
    apart = frame(0, car("V1", 100.0, 1), car("V2", 110.1, 1))  # 5.1 m
    assert lane_conflicts(s, apart) == []
    beside = frame(0, car("V1", 100.0, 1), car("V2", 100.0, 2))  # Euclidean 4 m, but in separate lanes
    assert lane_conflicts(s, beside) == []
    assert compute_metrics(s, [beside]).gap_violations == 1 and compute_metrics(s, [beside]).lane_conflict_frames == 0


def test_time_to_collision_to_the_leader_below_1_5_s_is_a_conflict() -> None:
    s = spec()
    # 20 m gap (25 m between centres): closing at 15 m/s -> TTC 1.33 s; at 12 m/s -> 1.67 s
    closing = frame(0, car("V1", 100.0, 1, 25.0), car("V2", 125.0, 1, 10.0))
    assert lane_conflicts(s, closing) == [("V1", "V2")]
    slower = frame(0, car("V1", 100.0, 1, 22.0), car("V2", 125.0, 1, 10.0))
    assert lane_conflicts(s, slower) == []
    opening = frame(0, car("V1", 100.0, 1, 10.0), car("V2", 125.0, 1, 25.0))
    assert lane_conflicts(s, opening) == []


def test_ttc_is_to_the_nearest_leader_only() -> None:
    s = spec()
    # V1 -> V3 alone would be 45 m closing at 35 m/s (1.29 s), but V2, not closing, is V1's leader
    f = frame(0, car("V1", 100.0, 1, 40.0), car("V2", 115.0, 1, 40.0), car("V3", 150.0, 1, 5.0))
    assert lane_conflicts(s, f) == [("V2", "V3")]  # 30 m closing at 35 m/s: 0.86 s


def test_a_vehicle_heading_into_the_next_lane_conflicts_with_a_close_vehicle_there() -> None:
    s = spec()
    # V1 still reported (and centred) in lane 1, turning toward lane 2 at 0.1 rad: lateral speed 1 m/s
    turning = car("V1", 100.0, 1, heading_rad=0.1)
    assert occupied_lanes(s, turning) == {1, 2}
    assert lane_conflicts(s, frame(0, turning, car("V2", 108.0, 2))) == [("V1", "V2")]  # 3 m gap in lane 2
    straight = car("V1", 100.0, 1)
    assert occupied_lanes(s, straight) == {1}
    assert lane_conflicts(s, frame(0, straight, car("V2", 108.0, 2))) == []


def test_a_vehicle_straddling_two_lanes_occupies_both_and_settling_occupies_one() -> None:
    s = spec()
    # reported in lane 2 (y = 4 is its centre) but 1.5 m toward lane 1, moving back to the centre: its body
    # (1 m half width) still reaches into lane 1's band, and it has no further target
    settling = car("V1", 100.0, 2, y_m=2.5, heading_rad=0.05)
    assert occupied_lanes(s, settling) == {1, 2}
    nearly = car("V1", 100.0, 2, y_m=3.8, heading_rad=0.02)
    assert occupied_lanes(s, nearly) == {2}  # toward its centre: neither lane 1 nor lane 3
    moving_on = car("V1", 100.0, 2, y_m=4.3, heading_rad=0.05)
    assert occupied_lanes(s, moving_on) == {2, 3}  # past its centre, still moving: heading for lane 3


def test_conflict_frames_count_frames_not_pairs() -> None:
    s = spec()
    crowded = frame(0, car("V1", 100.0, 1), car("V2", 104.0, 1), car("V3", 108.0, 1))
    free = frame(1, car("V1", 100.0, 1), car("V2", 120.0, 1), car("V3", 140.0, 1))
    assert len(lane_conflicts(s, crowded)) == 3
    assert lane_conflict_frames(s, [crowded, free, crowded]) == 2


def test_background_vehicles_take_part_in_conflicts() -> None:
    s = spec()
    assert lane_conflicts(s, frame(0, car("H1", 100.0, 4), car("V3", 102.0, 4))) == [("H1", "V3")]


def test_summary_adds_traffic_metrics_where_every_run_has_them() -> None:
    s = spec()
    frames = [frame(k, car("V1", 100, 1), car("V2", 200, 2), car("V3", 300, 3)) for k in range(5)]
    entry = {"scenario": "t", "mode": "mind", **compute_metrics(s, frames).as_dict()}
    old = {k: v for k, v in entry.items() if k in ("scenario", "mode", "completion_time_s", "gap_violations",
                                                   "unnecessary_braking", "unnecessary_braking_windowed")}
    summary = summarize([entry, entry])["t"]["mind"]
    assert summary["goal_reach_rate"]["mean"] == 0.0 and summary["lane_conflict_frames"]["n"] == 2
    assert "background_mean_speed_mps" not in summary
    mixed = summarize([entry, old])["t"]["mind"]
    assert "goal_reach_rate" not in mixed and mixed["completion_time_s"]["n"] == 2
    assert math.isclose(summary["mean_speed_mps"]["mean"], 10.0)
