"""Perception noise: seeded per run and vehicle, only on other vehicles, identical for identical seeds."""

from __future__ import annotations

from mindcavs_proto import BSM
from vehicle_agent.domain.perception import perceive, perception_rng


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
