"""The indexed road finds exactly highway-env's neighbours, collisions and closest lanes, on random worlds and runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from mindcavs_proto import ScenarioSpec
from sim_conductor.domain import world as world_module
from sim_conductor.domain.indexed_road import IndexedRoad, IndexedRoadNetwork
from sim_conductor.domain.world import World

from mindcavs.traffic import TrafficParams, generate


def _exit_road(vehicles: int) -> ScenarioSpec:
    """Three segments (one with an exit lane) and `vehicles` placeholders, moved around by the tests."""
    return ScenarioSpec.model_validate(
        {
            "name": "indexed",
            "timeout_s": 60.0,
            "road": {"lanes_count": 3, "length_m": 600.0, "exit": {"start_x_m": 200.0, "length_m": 150.0}},
            "vehicles": [
                {
                    "vehicle_id": f"V{k}",
                    "lane": 1 + k % 3,
                    "x_m": 10.0 + 9.0 * k,
                    "speed_mps": 10.0,
                    "goal": "keep lane",
                    "connected": k % 2 == 0,
                }
                for k in range(vehicles)
            ],
        }
    )


def _scatter(road: IndexedRoad, rng: np.random.Generator) -> None:
    """Random positions on and between lanes; a coarse grid makes ties in s frequent."""
    for v in road.vehicles:
        x = float(rng.choice([rng.uniform(-20.0, 640.0), round(rng.uniform(150.0, 400.0) / 2.0) * 2.0]))
        y = float(rng.choice([rng.integers(0, 4) * 4.0, rng.uniform(-3.0, 15.0)]))
        v.position = np.array([x, y])
        v.speed = float(rng.uniform(0.0, 30.0))
        v.on_state_update()  # lane_index from the new position, as after a step
    road.invalidate()


@pytest.mark.parametrize("seed", range(25))
def test_neighbours_on_random_worlds_are_highway_envs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = World(_exit_road(int(rng.integers(2, 60))))
    road = world.road
    assert isinstance(road, IndexedRoad)
    _scatter(road, rng)
    lanes = [(a, b, i) for a, to in road.network.graph.items() for b, ls in to.items() for i in range(len(ls))]
    for v in road.vehicles:
        for lane_index in [None, *lanes]:
            assert road.neighbour_vehicles(v, lane_index) == Road.neighbour_vehicles(road, v, lane_index), (
                seed,
                road.vehicles.index(v),
                lane_index,
            )


def test_neighbours_with_equal_positions_break_ties_as_highway_env() -> None:
    world = World(_exit_road(8))
    road = world.road
    for k, v in enumerate(road.vehicles):  # pairs of vehicles at the very same s in lane 1, one at the query's own s
        v.position = np.array([100.0 + 10.0 * (k // 2), 0.0])
        v.on_state_update()
    road.invalidate()
    for v in road.vehicles:
        assert road.neighbour_vehicles(v) == Road.neighbour_vehicles(road, v)


@pytest.mark.parametrize("seed", range(10))
def test_collision_candidates_hold_every_pair_the_spherical_check_lets_through(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    world = World(_exit_road(int(rng.integers(2, 80))))
    road = world.road
    _scatter(road, rng)
    dt = 0.05
    through = {
        (i, j)
        for i, a in enumerate(road.vehicles)
        for j, b in enumerate(road.vehicles)
        if i < j and not np.linalg.norm(b.position - a.position) > (a.diagonal + b.diagonal) / 2 + a.speed * dt
    }
    candidates = road._collision_candidates(dt)
    assert candidates == sorted(candidates) and through <= set(candidates)


def _frames(spec: ScenarioSpec, steps: int, road_class: type) -> list:
    """Frames of a world on `road_class`; highway-env's Road also gets highway-env's RoadNetwork."""
    network_class = IndexedRoadNetwork if road_class is IndexedRoad else RoadNetwork
    originals = world_module.IndexedRoad, world_module.IndexedRoadNetwork
    world_module.IndexedRoad, world_module.IndexedRoadNetwork = road_class, network_class
    try:
        world = World(spec, seed=0)
    finally:
        world_module.IndexedRoad, world_module.IndexedRoadNetwork = originals
    assert type(world.road) is road_class and type(world.road.network) is network_class
    out = []
    for _ in range(steps):
        world.advance()
        out.append(world.frame().model_dump_json())
    return out


@pytest.mark.parametrize("connected_share", [0.0, 0.5])
def test_mixed_traffic_runs_exactly_as_on_highway_envs_road(connected_share: float) -> None:
    spec = generate(TrafficParams(vehicles=40, connected_share=connected_share, seed=3))
    assert any(not v.connected for v in spec.vehicles)
    assert _frames(spec, 300, IndexedRoad) == _frames(spec, 300, Road)


def test_crashes_happen_exactly_as_on_highway_envs_road() -> None:
    # background vehicles packed far too close at different speeds: IDM cannot avoid every collision
    spec = ScenarioSpec.model_validate(
        {
            "name": "crashes",
            "timeout_s": 60.0,
            "road": {"lanes_count": 2},
            "vehicles": [
                {
                    "vehicle_id": f"H{k}",
                    "lane": 1 + k % 2,
                    "x_m": 20.0 + 3.0 * k,
                    "speed_mps": 5.0 + 3.0 * (k % 5),
                    "goal": "keep lane",
                    "connected": False,
                }
                for k in range(20)
            ],
        }
    )
    fast, slow = _frames(spec, 80, IndexedRoad), _frames(spec, 80, Road)
    assert '"crashed":true' in fast[-1]
    assert fast == slow


def test_a_background_vehicle_uses_the_indexed_search() -> None:
    world = World(_exit_road(4))
    assert any(isinstance(v, IDMVehicle) for v in world.road.vehicles)
    calls = []
    original = IndexedRoad._lane_view
    IndexedRoad._lane_view = lambda self, lane: calls.append(lane) or original(self, lane)
    try:
        world.advance()
    finally:
        IndexedRoad._lane_view = original
    assert calls  # the background vehicles' IDM/MOBIL queries went through the lane index


@pytest.mark.parametrize("seed", range(10))
def test_closest_lane_on_random_positions_is_highway_envs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    network = World(_exit_road(2)).road.network
    assert isinstance(network, IndexedRoadNetwork) and network._straight_lanes()  # every lane straight along +x
    lanes = [(a, b, i) for a, to in network.graph.items() for b, ls in to.items() for i in range(len(ls))]
    picked = set()
    for _ in range(2000):
        # on and between lanes, at and beyond segment ends (x = 200, 350), headings from straight to sideways;
        # a coarse grid makes equal distances to two lanes frequent
        x = float(rng.choice([rng.uniform(-50.0, 700.0), rng.choice([0.0, 200.0, 350.0, 600.0]),
                              round(rng.uniform(150.0, 400.0) / 5.0) * 5.0]))
        y = float(rng.choice([rng.uniform(-6.0, 18.0), rng.integers(0, 7) * 2.0]))
        heading = rng.choice([None, 0.0, float(rng.normal(0.0, 0.3)), float(rng.uniform(-3.2, 3.2))])
        position = np.array([x, y])
        got = network.get_closest_lane_index(position, heading)
        assert got == RoadNetwork.get_closest_lane_index(network, position, heading), (x, y, heading)
        picked.add(got)
    assert len(picked) == len(lanes)  # every lane of the network was the closest somewhere


def test_closest_lane_with_a_curved_lane_falls_back_to_highway_env() -> None:
    from highway_env.road.lane import CircularLane

    network = IndexedRoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [100.0, 0.0]))
    assert network._straight_lanes()
    network.add_lane("b", "c", CircularLane([100.0, 20.0], 20.0, -np.pi / 2, 0.0))
    assert network._straight_lanes() is None  # rebuilt after the lane was added, and refused
    for position in ([50.0, 1.0], [115.0, 12.0], [121.0, 20.0]):
        p = np.array(position)
        assert network.get_closest_lane_index(p, 0.3) == RoadNetwork.get_closest_lane_index(network, p, 0.3)


def test_the_conducted_steering_is_highway_envs_to_the_last_bit() -> None:
    spec = generate(TrafficParams(vehicles=8, connected_share=1.0, seed=4))
    world = World(spec, seed=0)
    vehicle = next(v for v in world.road.vehicles if isinstance(v, world_module.ConductedVehicle))
    rng = np.random.default_rng(11)
    lanes = [("s0", "s1", k) for k in range(spec.road.lanes_count)]
    for trial in range(3000):
        vehicle.position = np.array([rng.uniform(0, 400), rng.uniform(-6, 18)])
        vehicle.heading = float(rng.uniform(-1.2, 1.2))
        # crawling, standing and reversing speeds push the clips to both bounds
        vehicle.speed = float(rng.choice([0.0, -0.0, 1e-3, -2.0, rng.uniform(0, 40)]))
        lane = lanes[trial % len(lanes)]
        ours = world_module.ConductedVehicle.steering_control(vehicle, lane)
        theirs = ControlledVehicle.steering_control(vehicle, lane)
        assert ours == theirs or (math.isnan(ours) and math.isnan(theirs)), (trial, ours, theirs)
        assert math.copysign(1.0, ours) == math.copysign(1.0, theirs)


def _steered_frames(spec: ScenarioSpec, steps: int) -> list[str]:
    """Frames of a run in which connected vehicles change lanes and speed often (so steering does real work)."""
    world = World(spec, seed=0)
    ids = [v.vehicle_id for v in spec.vehicles if v.connected]
    out = []
    for step in range(steps):
        for k, vid in enumerate(ids):
            if (step + 7 * k) % 40 == 0:
                lane = 1 + (step // 40 + k) % spec.road.lanes_count
                world.apply_control(vid, lane, 8.0 + (step + k) % 5 * 4.0)
        world.advance()
        out.append(world.frame().model_dump_json())
    return out


def test_a_whole_run_steers_and_acts_exactly_as_highway_envs_controller(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = generate(TrafficParams(vehicles=24, connected_share=0.75, seed=6))
    fast = _steered_frames(spec, 240)
    assert len({f[f.index('"vehicles"'):] for f in fast}) == len(fast)  # the world moved
    monkeypatch.setattr(world_module.ConductedVehicle, "steering_control", ControlledVehicle.steering_control)
    monkeypatch.setattr(world_module.ConductedVehicle, "act", ControlledVehicle.act)
    assert _steered_frames(spec, 240) == fast
