"""World physics: straight driving, lane numbering, lane changes, bounded acceleration, exit lane, determinism."""

from __future__ import annotations

import pytest
from mindcavs_proto import ScenarioSpec, load_scenario
from sim_conductor.domain.world import (
    LANE_CHANGE_LANE_SWITCH_S,
    LANE_CHANGE_SETTLE_S,
    MAX_ACCELERATION_MPS2,
    MAX_TARGET_SPEED_MPS,
    World,
)


def variant(name: str, **vehicles: dict) -> ScenarioSpec:
    """A built-in scenario with some vehicles' initial fields replaced (e.g. V1={"lane": 4, "x_m": 380.0})."""
    data = load_scenario(name).model_dump()
    for v in data["vehicles"]:
        v.update(vehicles.get(v["vehicle_id"], {}))
    return ScenarioSpec.model_validate(data)


def bsm(world: World, vehicle_id: str):
    return next(b for b in world.bsms() if b.vehicle_id == vehicle_id)


def run(world: World, seconds: float, controls: dict[str, tuple[int, float]] | None = None) -> None:
    """Advance `seconds` of sim time, re-sending the given controls every step as the agents do."""
    for _ in range(round(seconds / world.dt_s)):
        for vid, (lane, speed) in (controls or {}).items():
            world.apply_control(vid, lane, speed)
        world.advance()


def test_initial_state_and_lane_numbering_lane_1_is_leftmost_at_y_0() -> None:
    world = World(load_scenario("S1"))
    v1, v2 = world.bsms()
    assert (v1.vehicle_id, v1.lane, v1.x_m, v1.y_m) == ("V1", 1, 56.0, 0.0)
    assert (v2.vehicle_id, v2.lane, v2.x_m, v2.y_m) == ("V2", 2, 50.0, 4.0)
    assert v1.speed_mps == pytest.approx(11.1111)
    assert (world.step, world.sim_time_s) == (0, 0.0)
    assert world.vehicle_ids == ("V1", "V2")


def test_every_lane_is_reported_with_its_paper_number() -> None:
    for lane in (1, 2, 3, 4):
        world = World(variant("S1", V1={"lane": lane, "x_m": 200.0}))
        assert bsm(world, "V1").lane == lane
        assert bsm(world, "V1").y_m == pytest.approx(4.0 * (lane - 1))
        world.advance()
        assert bsm(world, "V1").lane == lane


def test_vehicle_goes_straight_at_constant_speed() -> None:
    world = World(load_scenario("S1"))
    speed_mps = 11.1111
    xs = []
    for _ in range(50):
        world.advance()
        b = bsm(world, "V2")
        xs.append(b.x_m)
        assert b.y_m == pytest.approx(4.0, abs=1e-6)
        assert b.heading_rad == pytest.approx(0.0, abs=1e-6)
        assert b.speed_mps == pytest.approx(speed_mps, abs=1e-4)
        assert b.lane == 2
    steps = [b - a for a, b in zip(xs, xs[1:], strict=False)]
    assert steps == pytest.approx([speed_mps * 0.1] * len(steps), abs=2e-4)
    assert xs[-1] == pytest.approx(50.0 + 50 * speed_mps * 0.1, abs=1e-3)


def test_sim_time_does_not_drift() -> None:
    world = World(load_scenario("S1"))
    for _ in range(3):
        world.advance()
    assert (world.step, world.sim_time_s) == (3, 0.3)
    run(world, 100.0)
    assert (world.step, world.sim_time_s) == (1003, 100.3)
    assert world.frame().sim_time_s == 100.3


def test_one_lane_change_ends_in_the_target_lane_within_the_measured_times() -> None:
    world = World(load_scenario("S1"))
    world.apply_control("V2", 3, 11.1111)
    switch_s = settle_s = None
    for k in range(1, 51):
        world.advance()
        b = bsm(world, "V2")
        if switch_s is None and b.lane == 3:
            switch_s = k * 0.1
        if settle_s is None and abs(b.y_m - 8.0) < 0.2:
            settle_s = k * 0.1
    assert switch_s == pytest.approx(LANE_CHANGE_LANE_SWITCH_S)
    assert settle_s == pytest.approx(LANE_CHANGE_SETTLE_S)
    b = bsm(world, "V2")
    assert b.lane == 3
    assert b.y_m == pytest.approx(8.0, abs=0.01)
    assert b.heading_rad == pytest.approx(0.0, abs=1e-3)


def test_lane_changes_one_at_a_time_reach_lane_4() -> None:
    world = World(variant("S1", V2={"x_m": 0.0}))  # V2 far behind: S1's 6 m stagger leaves no room to cut in
    for lane in (2, 3, 4):
        run(world, 3.0, {"V1": (lane, 11.1111)})
        assert world.lane_of("V1") == lane
    assert bsm(world, "V1").y_m == pytest.approx(12.0, abs=0.05)
    assert not bsm(world, "V1").crashed


def test_target_lane_and_speed_are_clipped() -> None:
    world = World(load_scenario("S1"))
    world.apply_control("V1", 9, 1000.0)  # no lane 5 without an exit
    assert world.target_lane_of("V1") == 4
    assert world.road.vehicles[0].target_speed == MAX_TARGET_SPEED_MPS
    world.apply_control("V2", 0, -3.0)
    assert world.target_lane_of("V2") == 1
    assert world.road.vehicles[1].target_speed == 0.0


def test_unknown_vehicle_is_a_key_error() -> None:
    world = World(load_scenario("S1"))
    with pytest.raises(KeyError):
        world.apply_control("V9", 1, 10.0)
    with pytest.raises(KeyError):
        world.lane_of("V9")


def test_braking_is_bounded_by_6_mps2() -> None:
    world = World(load_scenario("S1"))
    speeds = [bsm(world, "V1").speed_mps]
    for _ in range(40):
        world.apply_control("V1", 1, 0.0)
        world.advance()
        speeds.append(bsm(world, "V1").speed_mps)
    drops = [a - b for a, b in zip(speeds, speeds[1:], strict=False)]
    assert max(drops) <= MAX_ACCELERATION_MPS2 * 0.1 + 1e-4
    assert drops[0] == pytest.approx(0.6, abs=1e-4)  # the bound is what limits it (P-control alone asks 18.5 m/s²)
    assert speeds[-1] == pytest.approx(0.0, abs=0.05)
    assert min(speeds) >= 0.0


def test_acceleration_is_bounded_by_6_mps2() -> None:
    world = World(load_scenario("S1"))
    speeds = [bsm(world, "V2").speed_mps]
    for _ in range(20):
        world.apply_control("V2", 2, MAX_TARGET_SPEED_MPS)
        world.advance()
        speeds.append(bsm(world, "V2").speed_mps)
    rises = [b - a for a, b in zip(speeds, speeds[1:], strict=False)]
    assert max(rises) <= 0.6 + 1e-4
    assert rises[0] == pytest.approx(0.6, abs=1e-4)


def test_s3_exit_lane_is_lane_5_and_reachable_from_lane_4() -> None:
    world = World(variant("S3", V1={"lane": 4, "x_m": 370.0}))
    run(world, 2.0, {"V1": (5, 11.1111)})  # x < 400: the exit lane does not exist yet, lane 5 clips to 4
    assert world.lane_of("V1") == 4
    assert bsm(world, "V1").y_m == pytest.approx(12.0, abs=1e-6)
    run(world, 4.0, {"V1": (5, 11.1111)})  # past x = 400 the normal lane-change controller takes it in
    b = bsm(world, "V1")
    assert b.x_m > 400.0
    assert b.lane == 5
    assert b.y_m == pytest.approx(16.0, abs=0.2)
    run(world, 20.0, {"V1": (5, 11.1111)})  # beyond the exit's end (x = 600) it runs on in the exit lane
    b = bsm(world, "V1")
    assert b.x_m > 600.0
    assert (b.lane, b.y_m) == (5, pytest.approx(16.0, abs=1e-3))


def test_s3_lane_4_without_exit_request_stays_lane_4_through_every_segment() -> None:
    world = World(variant("S3", V1={"lane": 4, "x_m": 370.0}))
    lanes = set()
    for _ in range(300):  # 30 s at 11.1 m/s: x from 370 to ~703, across both segment ends
        world.advance()
        lanes.add(world.lane_of("V1"))
    assert lanes == {4}
    assert bsm(world, "V1").y_m == pytest.approx(12.0, abs=1e-6)


def test_s3_lane_changes_among_the_highway_lanes_work_across_segment_ends() -> None:
    world = World(variant("S3", V2={"lane": 1, "x_m": 390.0}))
    run(world, 3.0, {"V2": (2, 11.1111)})  # changes lane while crossing x = 400
    assert world.lane_of("V2") == 2
    run(world, 17.0, {"V2": (3, 11.1111)})  # and while crossing x = 600
    assert world.lane_of("V2") == 3
    assert bsm(world, "V2").y_m == pytest.approx(8.0, abs=0.01)


def test_rear_end_collision_sets_crashed() -> None:
    world = World(variant("S1", V2={"lane": 1, "x_m": 40.0}))  # V2 behind V1 in lane 1
    assert not any(b.crashed for b in world.bsms())
    run(world, 5.0, {"V2": (1, 25.0), "V1": (1, 11.1111)})
    assert all(b.crashed for b in world.bsms())


def test_frame_matches_bsms_and_is_compactly_rounded() -> None:
    world = World(load_scenario("S2"))
    run(world, 1.7, {"V1": (2, 12.0), "V2": (1, 10.0)})
    frame, bsms = world.frame(), world.bsms()
    assert (frame.step, frame.sim_time_s) == (17, 1.7)
    for v, b in zip(frame.vehicles, bsms, strict=True):
        assert (v.vehicle_id, v.x_m, v.y_m, v.speed_mps, v.lane, v.heading_rad) == (
            b.vehicle_id,
            b.x_m,
            b.y_m,
            b.speed_mps,
            b.lane,
            b.heading_rad,
        )
        assert b.step == 17
        assert round(v.x_m, 4) == v.x_m and round(v.heading_rad, 5) == v.heading_rad
    assert "-0.0," not in frame.model_dump_json()


def test_same_scenario_gives_identical_frames() -> None:
    def trace(seed: int) -> list[str]:
        world = World(load_scenario("S3"), seed=seed)
        out = []
        for k in range(300):
            world.apply_control("V1", 1 + min(k // 40, 4), 11.1111 - (k % 50) * 0.05)
            world.apply_control("V2", 2, 11.1111)
            world.advance()
            out.append(world.frame().model_dump_json())
        return out

    first = trace(0)
    assert first == trace(0)
    assert first == trace(7)  # the dynamics draw no random numbers at all
    assert len(set(first)) == len(first)


def test_a_turn_signal_shows_in_the_bsms_after_the_step_it_was_sent_and_goes_off_without_a_control() -> None:
    world = World(load_scenario("S1"))
    assert {b.turn_signal for b in world.bsms()} == {0}
    world.apply_control("V1", bsm(world, "V1").lane, 11.1111, turn_signal=1)
    world.apply_control("V2", bsm(world, "V2").lane, 11.1111, turn_signal=-1)
    world.advance()
    assert (bsm(world, "V1").turn_signal, bsm(world, "V2").turn_signal) == (1, -1)
    assert '"turn_signal":1' in bsm(world, "V1").model_dump_json()
    world.apply_control("V1", bsm(world, "V1").lane, 11.1111)  # V1 stops signalling, V2 sends nothing
    world.advance()
    assert (bsm(world, "V1").turn_signal, bsm(world, "V2").turn_signal) == (0, 0)
    assert "turn_signal" not in bsm(world, "V1").model_dump_json()  # off: the BSM keeps the bytes it had


def test_a_lateral_offset_moves_the_vehicle_beside_its_lane_centre_inside_the_lane_and_back() -> None:
    world = World(load_scenario("S1"))
    run(world, 3.0, {})
    before = bsm(world, "V2").y_m
    for _ in range(30):  # 3 s: the world's steering settles an offset in about that time
        world.apply_control("V1", 1, 11.1111, lateral_offset_m=-0.7)
        world.apply_control("V2", 2, 11.1111, lateral_offset_m=5.0)  # more than the lane has room for: clipped
        world.advance()
    v1, v2 = bsm(world, "V1"), bsm(world, "V2")
    assert v1.y_m == pytest.approx(-0.7, abs=0.02) and v1.lane == 1
    assert v2.y_m == pytest.approx(before + 1.0, abs=0.03) and v2.lane == 2  # body edge on the lane line, not over
    for _ in range(40):
        world.apply_control("V1", 1, 11.1111)
        world.apply_control("V2", 2, 11.1111)
        world.advance()
    assert bsm(world, "V1").y_m == pytest.approx(0.0, abs=0.02)
    assert bsm(world, "V2").y_m == pytest.approx(4.0, abs=0.02)

