"""Perception noise: seeded per run and vehicle, only on other vehicles, the same with or without a range."""

from __future__ import annotations

import numpy as np
from mindcavs_proto import BSM, RoadSpec
from vehicle_agent.domain.perception import observe, perceive, perception_rng


def _bsms():
    return (
        BSM(vehicle_id="V2", step=3, sim_time_s=0.3, x_m=50.0, y_m=4.0, speed_mps=11.0, heading_rad=0, lane=2),
        BSM(vehicle_id="V1", step=3, sim_time_s=0.3, x_m=56.0, y_m=0.0, speed_mps=11.0, heading_rad=0, lane=1),
    )


def test_noise_touches_only_others_and_is_seeded():
    a = perceive("V1", _bsms(), perception_rng(7, "V1"), x_sigma_m=0.3, speed_sigma_mps=0.15)
    b = perceive("V1", _bsms(), perception_rng(7, "V1"), x_sigma_m=0.3, speed_sigma_mps=0.15)
    c = perceive("V1", _bsms(), perception_rng(8, "V1"), x_sigma_m=0.3, speed_sigma_mps=0.15)
    assert a == b and a != c
    ego = next(x for x in a if x.vehicle_id == "V1")
    other = next(x for x in a if x.vehicle_id == "V2")
    assert ego == _bsms()[1]
    assert other.x_m != 50.0 and abs(other.x_m - 50.0) < 3.0 and other.lane == 2


def test_zero_sigma_is_exact_and_vehicles_draw_differently():
    assert perceive("V1", _bsms(), perception_rng(1, "V1"), x_sigma_m=0, speed_sigma_mps=0) == tuple(
        sorted(_bsms(), key=lambda b: b.vehicle_id))
    from_v1 = perceive("V1", _bsms(), perception_rng(1, "V1"), x_sigma_m=0.3, speed_sigma_mps=0.1)
    from_v2 = perceive("V2", _bsms(), perception_rng(1, "V2"), x_sigma_m=0.3, speed_sigma_mps=0.1)
    seen_by_v1 = next(x for x in from_v1 if x.vehicle_id == "V2").x_m - 50.0
    seen_by_v2 = next(x for x in from_v2 if x.vehicle_id == "V1").x_m - 56.0
    assert seen_by_v1 != seen_by_v2


def _fleet(rng, n: int) -> list[BSM]:
    # Vehicles spread ~ +-120 m around x = 500, many of them near the 100 m sensor range, ids out of order.
    return [
        BSM(vehicle_id=f"V{k}", step=1, sim_time_s=0.1, x_m=round(500.0 + float(rng.uniform(-120, 120)), 4),
            y_m=4.0 * int(rng.integers(0, 4)), speed_mps=round(float(rng.uniform(0, 30)), 4), heading_rad=0.0,
            lane=1)
        for k in rng.permutation(n) + 1
    ]


def test_perceiving_within_the_sensor_range_gives_what_observe_keeps_of_the_whole_list():
    road = RoadSpec(lanes_count=4, lane_width_m=4.0, length_m=2000.0)
    world_rng = np.random.default_rng(3)
    compared = kept_out = 0
    for trial in range(200):
        fleet = _fleet(world_rng, int(world_rng.integers(1, 40)))
        ego = fleet[int(world_rng.integers(0, len(fleet)))].vehicle_id
        sigma = (0.0, 0.0) if trial % 10 == 0 else (0.3, 0.15)
        whole_rng, near_rng = perception_rng(trial, ego), perception_rng(trial, ego)
        whole = perceive(ego, fleet, whole_rng, x_sigma_m=sigma[0], speed_sigma_mps=sigma[1])
        # a tuple, as a tick carries them: its sorted table is kept for the process's other vehicles
        near = perceive(ego, tuple(fleet), near_rng, x_sigma_m=sigma[0], speed_sigma_mps=sigma[1], within_m=100.0)
        assert set(near) <= set(whole)  # the same copies, noise and rounding included
        a = observe(ego, whole, road, 1, 0.1, sensor_range_m=100.0)
        b = observe(ego, near, road, 1, 0.1, sensor_range_m=100.0)
        assert a == b
        assert whole_rng.normal() == near_rng.normal()  # the generator moved on by exactly as much
        compared += len(a.neighbours)
        kept_out += len(whole) - len(near)
    assert compared > 500 and kept_out > 500  # both sides of the range were exercised


def test_a_tick_without_the_ego_or_with_its_id_twice_is_perceived_like_the_whole_list():
    fleet = tuple(_fleet(np.random.default_rng(5), 12))
    whole = perceive("V99", fleet, perception_rng(1, "V99"), x_sigma_m=0.3, speed_sigma_mps=0.15)
    # no ego: no centre to measure a range from, so everything (observe then refuses the missing ego)
    assert perceive("V99", fleet, perception_rng(1, "V99"), x_sigma_m=0.3, speed_sigma_mps=0.15,
                    within_m=60.0) == whole
    ego = fleet[3].vehicle_id
    twice = (*fleet, fleet[3].model_copy(update={"x_m": fleet[3].x_m + 1.0}))
    whole = perceive(ego, twice, perception_rng(1, ego), x_sigma_m=0.3, speed_sigma_mps=0.15)
    near = perceive(ego, twice, perception_rng(1, ego), x_sigma_m=0.3, speed_sigma_mps=0.15, within_m=60.0)
    assert [b for b in whole if b in near] == list(near)  # a subsequence of the whole list, both ego entries kept
    assert sum(b.vehicle_id == ego for b in near) == 2 and len(near) < len(whole)
