"""Metrics on hand-built telemetry with known answers, and the results.json summary statistics."""

from __future__ import annotations

import json
import math

import pytest
from mindcavs_proto import ScenarioSpec, TelemetryFrame, VehicleTelemetry, load_scenario
from sim_conductor.domain.metrics import (
    SUMMARY_METRICS,
    RunMetrics,
    compute_metrics,
    gap_violations,
    min_pair_distance_m,
    read_telemetry,
    summarize,
    t_critical,
    unnecessary_braking,
    unnecessary_braking_windowed,
)

DT_S = 0.1
KMH = 1 / 3.6  # [m/s] per km/h


def frame(step: int, *vehicles: tuple[str, float, float, float, int]) -> TelemetryFrame:
    """A frame at step * 0.1 s; each vehicle is (id, x_m, y_m, speed_mps, lane)."""
    return TelemetryFrame(
        step=step,
        sim_time_s=round(step * DT_S, 6),
        vehicles=tuple(
            VehicleTelemetry(vehicle_id=vid, x_m=x, y_m=y, speed_mps=s, lane=lane, heading_rad=0.0)
            for vid, x, y, s, lane in vehicles
        ),
    )


def speed_run(speeds_mps: list[float], other_gap_m: float = 200.0, other_y_m: float = 4.0) -> list[TelemetryFrame]:
    """V1 with the given speed profile at (100, 0), V2 at a fixed offset (other_gap_m, other_y_m), a frame per speed."""
    return [
        frame(k, ("V1", 100.0, 0.0, s, 1), ("V2", 100.0 + other_gap_m, other_y_m, 11.0, 1 + round(other_y_m / 4)))
        for k, s in enumerate(speeds_mps)
    ]


@pytest.fixture
def s1() -> ScenarioSpec:
    return load_scenario("S1")


# --- completion --------------------------------------------------------------------------------------------------


def test_completion_time_from_first_frame_to_first_frame_with_goals(s1: ScenarioSpec) -> None:
    # starts at step 5 (t = 0.5 s) so the time must be relative to the first frame, not to t = 0
    frames = [
        frame(5 + k, ("V1", 50.0 + k, 0.0, 11.0, 1 if k < 12 else 4), ("V2", 0.0, 4.0, 11.0, 2)) for k in range(20)
    ]
    m = compute_metrics(s1, frames)
    assert m.completed is True
    assert m.completion_time_s == pytest.approx(1.2)


def test_completion_counts_goal_reached_only_once_reached_then_lost_still_completes(s1: ScenarioSpec) -> None:
    lanes = [1, 2, 3, 4, 3, 3]
    frames = [frame(k, ("V1", 50.0, 0.0, 11.0, lane), ("V2", 0.0, 4.0, 11.0, 2)) for k, lane in enumerate(lanes)]
    assert compute_metrics(s1, frames).completion_time_s == pytest.approx(0.3)


def test_timeout_when_goal_never_reached(s1: ScenarioSpec) -> None:
    frames = [frame(k, ("V1", 50.0, 0.0, 11.0, 3), ("V2", 0.0, 4.0, 11.0, 2)) for k in range(30)]
    m = compute_metrics(s1, frames)
    assert m.completed is False
    assert m.completion_time_s == s1.timeout_s


def test_goal_reached_after_timeout_is_not_completed(s1: ScenarioSpec) -> None:
    short = s1.model_copy(update={"timeout_s": 1.0})
    frames = [frame(k, ("V1", 50.0, 0.0, 11.0, 4 if k >= 15 else 1), ("V2", 0.0, 4.0, 11.0, 2)) for k in range(20)]
    m = compute_metrics(short, frames)
    assert (m.completed, m.completion_time_s) == (False, 1.0)


def test_no_frames_is_an_error(s1: ScenarioSpec) -> None:
    with pytest.raises(ValueError):
        compute_metrics(s1, [])


# --- gap violations ----------------------------------------------------------------------------------------------


def test_gap_violations_count_frames_with_any_close_pair(s1: ScenarioSpec) -> None:
    frames = [
        frame(0, ("V1", 0.0, 0.0, 11.0, 1), ("V2", 3.0, 4.0, 11.0, 2)),  # 5.0 m exactly: not closer than d_safe
        frame(1, ("V1", 0.0, 0.0, 11.0, 1), ("V2", 2.9, 4.0, 11.0, 2)),  # 4.94 m: violation
        frame(2, ("V1", 0.0, 0.0, 11.0, 1), ("V2", 10.0, 0.0, 11.0, 1)),  # 10 m
        frame(3, ("V1", 0.0, 0.0, 11.0, 1), ("V2", 1.0, 0.0, 11.0, 1), ("V3", 2.0, 0.0, 11.0, 1)),  # two pairs: 1 frame
        frame(4, ("V1", 0.0, 0.0, 11.0, 1), ("V2", 0.0, 4.0, 11.0, 2)),  # 4 m side by side: violation
    ]
    assert gap_violations(s1, frames) == 3
    assert min_pair_distance_m(frames) == pytest.approx(1.0)


def test_min_pair_distance_is_none_for_a_lone_vehicle() -> None:
    assert min_pair_distance_m([frame(0, ("V1", 0.0, 0.0, 11.0, 1))]) is None


# --- literal braking ---------------------------------------------------------------------------------------------


def test_literal_braking_fires_on_a_6_kmh_drop_with_nobody_near(s1: ScenarioSpec) -> None:
    v0 = 40 * KMH
    frames = speed_run([v0, v0, v0 - 6 * KMH, v0 - 6 * KMH])
    assert unnecessary_braking(s1, frames) == 1


def test_literal_braking_does_not_fire_when_another_vehicle_is_within_d_conf(s1: ScenarioSpec) -> None:
    v0 = 40 * KMH
    assert unnecessary_braking(s1, speed_run([v0, v0 - 6 * KMH], other_gap_m=30.0)) == 0
    # Euclidean: 50 m ahead in the same lane is not farther than d_conf; 49.9 m ahead one lane over is (50.06 m)
    assert unnecessary_braking(s1, speed_run([v0, v0 - 6 * KMH], other_gap_m=50.0, other_y_m=0.0)) == 0
    assert unnecessary_braking(s1, speed_run([v0, v0 - 6 * KMH], other_gap_m=50.5, other_y_m=0.0)) == 1
    assert unnecessary_braking(s1, speed_run([v0, v0 - 6 * KMH], other_gap_m=49.9, other_y_m=4.0)) == 1


def test_literal_braking_needs_more_than_delta_b(s1: ScenarioSpec) -> None:
    v0 = 40 * KMH
    assert unnecessary_braking(s1, speed_run([v0, v0 - 5 * KMH])) == 0  # exactly 5 km/h is not "more than"
    assert unnecessary_braking(s1, speed_run([v0, v0 - 4 * KMH, v0 - 8 * KMH])) == 0  # two 4 km/h frames
    assert unnecessary_braking(s1, speed_run([v0, v0 + 6 * KMH])) == 0  # acceleration


def test_literal_braking_counts_per_vehicle(s1: ScenarioSpec) -> None:
    v0 = 40 * KMH
    frames = [
        frame(0, ("V1", 0.0, 0.0, v0, 1), ("V2", 300.0, 4.0, v0, 2)),
        frame(1, ("V1", 1.0, 0.0, v0 - 6 * KMH, 1), ("V2", 301.0, 4.0, v0 - 7 * KMH, 2)),
    ]
    assert unnecessary_braking(s1, frames) == 2


def test_literal_braking_cannot_fire_at_the_world_acceleration_bound(s1: ScenarioSpec) -> None:
    # 6 m/s² over 0.1 s is 2.16 km/h: the reason the windowed variant exists
    speeds = [max(0.0, 11.1111 - 0.6 * k) for k in range(25)]
    assert unnecessary_braking(s1, speed_run(speeds)) == 0
    assert unnecessary_braking_windowed(s1, speed_run(speeds)) > 0


# --- windowed braking --------------------------------------------------------------------------------------------


def test_windowed_braking_counts_a_long_episode_once_not_per_frame(s1: ScenarioSpec) -> None:
    # 0.6 km/h per frame for 12 frames: 7.2 km/h over 1.2 s; the 1 s drop exceeds 5 km/h at frames 9..12,
    # a per-frame count would give 4
    v0 = 40 * KMH
    speeds = [v0] * 3 + [v0 - 0.6 * KMH * k for k in range(1, 13)] + [v0 - 7.2 * KMH] * 10
    assert unnecessary_braking_windowed(s1, speed_run(speeds)) == 1
    assert unnecessary_braking(s1, speed_run(speeds)) == 0


def test_windowed_braking_counts_once_per_delta_b_of_speed_shed(s1: ScenarioSpec) -> None:
    # 2.16 km/h per frame (the world's bound) from 40 km/h to 0: 40 km/h shed in ~1.85 s
    speeds = [max(0.0, 40 * KMH - 0.6 * k) for k in range(30)]
    # drops > 5 km/h are reached every 3 frames (6.48 km/h), 40 km/h of braking -> 6 events
    assert unnecessary_braking_windowed(s1, speed_run(speeds)) == 6


def test_windowed_braking_ignores_slow_deceleration(s1: ScenarioSpec) -> None:
    # 0.4 km/h per frame = 4 km/h per 1 s window: never more than 5 km/h within the window
    v0 = 40 * KMH
    speeds = [v0 - 0.4 * KMH * k for k in range(40)]
    assert unnecessary_braking_windowed(s1, speed_run(speeds)) == 0


def test_windowed_braking_counts_separate_episodes_and_respects_d_conf(s1: ScenarioSpec) -> None:
    v0 = 40 * KMH
    episode = [v0 - 1.5 * KMH * k for k in range(5)]  # 6 km/h in 0.4 s
    speeds = episode + [episode[-1]] * 20 + [episode[-1] - 1.5 * KMH * k for k in range(1, 5)]
    assert unnecessary_braking_windowed(s1, speed_run(speeds)) == 2
    assert unnecessary_braking_windowed(s1, speed_run(speeds, other_gap_m=20.0)) == 0


def test_windowed_braking_with_a_one_frame_window_equals_the_literal_count(s1: ScenarioSpec) -> None:
    one_frame = s1.model_copy(update={"braking_window_s": DT_S})
    v0 = 40 * KMH
    speeds = [v0, v0 - 6 * KMH, v0 - 12 * KMH, v0 - 14 * KMH, v0 - 20 * KMH, v0 - 20 * KMH]
    assert unnecessary_braking_windowed(one_frame, speed_run(speeds)) == unnecessary_braking(s1, speed_run(speeds)) == 3


# --- run metrics and telemetry files -----------------------------------------------------------------------------


def test_compute_metrics_gives_every_field(s1: ScenarioSpec) -> None:
    frames = [frame(k, ("V1", 60.0, 0.0, 11.0, 4), ("V2", 50.0, 4.0, 11.0, 2)) for k in range(3)]
    m = compute_metrics(s1, frames)
    assert isinstance(m, RunMetrics)
    assert m.as_dict() == {
        "completed": True,
        "completion_time_s": 0.0,
        "gap_violations": 0,
        "unnecessary_braking": 0,
        "unnecessary_braking_windowed": 0,
        "min_pair_distance_m": pytest.approx(math.hypot(10.0, 4.0), abs=1e-4),
        "goal_reach_rate": 1.0,
        "mean_vehicle_completion_time_s": 0.0,
        "mean_speed_mps": 11.0,
        "background_mean_speed_mps": None,
        "mean_delay_s": pytest.approx(0.2 - 0.0, abs=1e-4),  # 0.2 s standing still instead of 2.2 m of progress
        "standstill_vehicle_s": 0.0,
        "crashed_vehicles": 0,
        "lane_conflict_frames": 0,
    }


def test_read_telemetry_round_trips_and_names_bad_lines(tmp_path) -> None:
    frames = [frame(k, ("V1", 1.0 * k, 0.0, 11.0, 1)) for k in range(3)]
    path = tmp_path / "telemetry.jsonl"
    path.write_text("\n".join(f.model_dump_json() for f in frames) + "\n\n", encoding="utf-8")
    assert read_telemetry(path) == frames
    path.write_text(frames[0].model_dump_json() + '\n{"step": 1}\n', encoding="utf-8")
    with pytest.raises(ValueError, match=r"telemetry.jsonl:2"):
        read_telemetry(path)


# --- summary -----------------------------------------------------------------------------------------------------


def _run(scenario: str, mode: str, completion_s: float, gaps: int = 0, brakes: int = 0, windowed: int = 0) -> dict:
    return {
        "scenario": scenario,
        "mode": mode,
        "seed": 0,
        "metrics": {
            "completed": True,
            "completion_time_s": completion_s,
            "gap_violations": gaps,
            "unnecessary_braking": brakes,
            "unnecessary_braking_windowed": windowed,
        },
    }


def test_summary_mean_std_and_student_t_interval() -> None:
    summary = summarize([_run("S1", "mind", 1.0), _run("S1", "mind", 2.0), _run("S1", "mind", 3.0)])
    stats = summary["S1"]["mind"]["completion_time_s"]
    t_975_2 = math.sqrt(2) * 0.95 / math.sqrt(1 - 0.95**2)  # Student t, 97.5 % quantile, df = 2 (closed form)
    half = t_975_2 * 1.0 / math.sqrt(3)
    assert stats["mean"] == pytest.approx(2.0)
    assert stats["std"] == pytest.approx(1.0)  # sample std (ddof = 1); population std would be 0.816
    assert stats["ci95"] == pytest.approx([2.0 - half, 2.0 + half])
    assert stats["n"] == 3
    assert set(summary["S1"]["mind"]) == set(SUMMARY_METRICS)


@pytest.mark.parametrize(
    ("df", "expected"),
    [
        (1, 12.7062047362),
        (2, 4.3026527297),
        (3, 3.1824463053),
        (4, 2.7764451052),
        (9, 2.2621571627),
        (29, 2.0452296421),
        (100, 1.9839715184),
        (1000, 1.9623390808),
    ],
)
def test_t_critical_matches_the_student_t_table(df: int, expected: float) -> None:
    assert t_critical(df) == pytest.approx(expected, abs=1e-9)


def test_t_critical_other_confidence_and_bad_input() -> None:
    assert t_critical(9, 0.99) == pytest.approx(3.2498355416, abs=1e-9)
    assert t_critical(1, 0.5) == pytest.approx(1.0)  # Cauchy: P(|T| <= 1) = 1/2
    with pytest.raises(ValueError):
        t_critical(0)


def test_summary_of_one_run_collapses_the_interval() -> None:
    stats = summarize([_run("S2", "ia", 42.5, gaps=3)])["S2"]["ia"]
    assert stats["completion_time_s"] == {"mean": 42.5, "std": 0.0, "ci95": [42.5, 42.5], "n": 1}
    assert stats["gap_violations"]["mean"] == 3.0


def test_summary_groups_by_scenario_and_mode_and_does_not_clip_the_lower_bound() -> None:
    runs = [
        _run("S1", "ia", 30.0, brakes=0),
        _run("S1", "ia", 30.0, brakes=0),
        _run("S1", "ia", 30.0, brakes=1),
        _run("S1", "fcfs", 40.0),
        _run("S3", "mind", 39.0),
    ]
    summary = summarize(runs)
    assert list(summary) == ["S1", "S3"]
    assert list(summary["S1"]) == ["fcfs", "ia"]
    brakes = summary["S1"]["ia"]["unnecessary_braking"]
    assert brakes["mean"] == pytest.approx(1 / 3)
    assert brakes["ci95"][0] < 0  # a count's interval may go below 0; documented, not clipped
    assert summary["S1"]["ia"]["completion_time_s"]["std"] == 0.0
    json.dumps(summary)  # results.json must be serialisable


def test_summary_accepts_flat_runs() -> None:
    flat = {"scenario": "S1", "mode": "marl", **_run("S1", "marl", 10.0)["metrics"]}
    assert summarize([flat])["S1"]["marl"]["completion_time_s"]["mean"] == 10.0
