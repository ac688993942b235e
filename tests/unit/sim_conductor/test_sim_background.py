"""Background traffic in the world: highway-env's own IDM/MOBIL vehicles beside the controlled ones, seeded."""

from __future__ import annotations

import json

import pytest
from highway_env.vehicle.behavior import IDMVehicle
from mindcavs_proto import ScenarioSpec, load_scenario
from sim_conductor.domain.world import ConductedVehicle, World


def scenario(*vehicles: dict, lanes: int = 2, **extra: object) -> ScenarioSpec:
    defaults = {"speed_mps": 11.0, "goal": "keep lane"}
    return ScenarioSpec.model_validate({
        "name": "bg", "timeout_s": 60.0, "road": {"lanes_count": lanes},
        "vehicles": [{**defaults, **v} for v in vehicles], **extra,
    })


def bsm(world: World, vehicle_id: str):
    return next(b for b in world.bsms() if b.vehicle_id == vehicle_id)


def drive(world: World, seconds: float, controls: dict[str, tuple[int, float]]) -> None:
    for _ in range(round(seconds / world.dt_s)):
        for vid, (lane, speed) in controls.items():
            world.apply_control(vid, lane, speed)
        world.advance()


def test_background_vehicles_are_highway_env_idm_vehicles_marked_non_connected() -> None:
    world = World(scenario({"vehicle_id": "V1", "lane": 1, "x_m": 50.0},
                           {"vehicle_id": "H1", "lane": 2, "x_m": 60.0, "connected": False}))
    assert type(world.road.vehicles[0]) is ConductedVehicle and type(world.road.vehicles[1]) is IDMVehicle
    assert world.background_vehicle_ids == ("H1",)
    assert (bsm(world, "V1").connected, bsm(world, "H1").connected) == (True, False)
    assert [v.connected for v in world.frame().vehicles] == [True, False]
    with pytest.raises(ValueError, match="H1 is background traffic"):
        world.apply_control("H1", 1, 5.0)


def test_a_background_vehicle_follows_a_slow_leader_without_hitting_it() -> None:
    # MOBIL cannot pass (one lane): IDM alone must brake from 13 m/s to the leader's 5 m/s
    world = World(scenario({"vehicle_id": "V1", "lane": 1, "x_m": 100.0, "speed_mps": 5.0},
                           {"vehicle_id": "H1", "lane": 1, "x_m": 50.0, "speed_mps": 13.0, "connected": False},
                           lanes=1))
    drive(world, 30.0, {"V1": (1, 5.0)})
    h1, v1 = bsm(world, "H1"), bsm(world, "V1")
    assert not h1.crashed and h1.speed_mps == pytest.approx(5.0, abs=0.2)
    assert v1.x_m - h1.x_m > 10.0  # IDM's jam distance and time gap, not bumper to bumper


def test_a_background_vehicle_changes_lanes_to_pass_a_slow_leader() -> None:
    world = World(scenario({"vehicle_id": "V1", "lane": 1, "x_m": 100.0, "speed_mps": 5.0},
                           {"vehicle_id": "H1", "lane": 1, "x_m": 50.0, "speed_mps": 13.0, "connected": False}))
    drive(world, 20.0, {"V1": (1, 5.0)})
    h1 = bsm(world, "H1")
    assert h1.lane == 2 and h1.x_m > bsm(world, "V1").x_m and not h1.crashed


def test_mixed_traffic_repeats_exactly_for_a_seed_and_jitter_differs_between_seeds() -> None:
    spec = scenario(*({"vehicle_id": f"V{k}", "lane": 1 + k % 2, "x_m": 50.0 + 9 * k} for k in range(1, 4)),
                    *({"vehicle_id": f"H{k}", "lane": 1 + k % 2, "x_m": 40.0 + 9 * k + 4.5, "connected": False,
                       "speed_mps": 12.0 + k} for k in range(1, 4)),
                    jitter={"position_m": 1.0, "speed_mps": 0.5})

    def trace(seed: int) -> list[str]:
        world = World(spec, seed=seed)
        out = [world.frame().model_dump_json(exclude_none=True)]
        for _ in range(200):
            for vid in ("V1", "V2", "V3"):
                world.apply_control(vid, world.lane_of(vid), 11.0)
            world.advance()
            out.append(world.frame().model_dump_json(exclude_none=True))
        return out

    first = trace(4)
    assert first == trace(4)
    assert first[0] != trace(5)[0]
    assert '"connected":false' in first[-1]


@pytest.mark.parametrize("name", ["S1", "S2", "S3", "S4"])
def test_frames_and_bsms_of_all_connected_scenarios_carry_no_new_keys(name: str) -> None:
    world = World(load_scenario(name), seed=3)
    world.advance()
    keys = {key for v in json.loads(world.frame().model_dump_json(exclude_none=True))["vehicles"] for key in v}
    assert keys == {"vehicle_id", "x_m", "y_m", "speed_mps", "lane", "heading_rad"}
    assert all("connected" not in b.model_dump_json() for b in world.bsms())
