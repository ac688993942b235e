"""The shared speed governor: headway keeping, limits and determinism."""

from __future__ import annotations

import pytest
from vehicle_agent.domain.lanes import Neighbour
from vehicle_agent.domain.longitudinal import (
    DEFAULT_GOVERNOR,
    FALLBACK_GOVERNOR,
    governed_speed,
    safe_speed,
)

LIMIT = 13.8889


def _leader(gap_m: float, speed_mps: float) -> Neighbour:
    return Neighbour(vehicle_id="L", dx_m=gap_m + 5.0, gap_m=gap_m, speed_mps=speed_mps)


def test_free_road_gives_desired_speed_capped_by_the_limit():
    assert safe_speed(11.1, None, 12.0, speed_limit_mps=LIMIT) == 12.0
    assert safe_speed(11.1, None, 30.0, speed_limit_mps=LIMIT) == LIMIT
    assert safe_speed(11.1, None, -1.0, speed_limit_mps=LIMIT) == 0.0


def test_at_the_desired_headway_the_ego_matches_the_leader():
    ego = 11.0
    gap = DEFAULT_GOVERNOR.min_gap_m + DEFAULT_GOVERNOR.time_headway_s * ego
    assert safe_speed(ego, _leader(gap, 10.0), 13.0, speed_limit_mps=LIMIT) == pytest.approx(10.0)


def test_a_close_leader_slows_the_ego_and_a_far_one_does_not():
    close = safe_speed(11.1, _leader(3.0, 11.1), 11.1, speed_limit_mps=LIMIT)
    far = safe_speed(11.1, _leader(80.0, 11.1), 11.1, speed_limit_mps=LIMIT)
    assert close < 11.1 - 2.0
    assert far == pytest.approx(11.1)


def test_speed_grows_with_the_gap_and_never_exceeds_the_limit():
    speeds = [safe_speed(11.1, _leader(g, 20.0), 40.0, speed_limit_mps=LIMIT) for g in range(0, 100, 5)]
    assert speeds == sorted(speeds)
    assert max(speeds) <= LIMIT


def test_stopped_leader_at_min_gap_means_stop():
    assert safe_speed(5.0, _leader(DEFAULT_GOVERNOR.min_gap_m, 0.0), 11.1, speed_limit_mps=LIMIT) == 0.0


def test_fallback_governor_keeps_a_wider_headway():
    leader = _leader(25.0, 11.1)
    normal = safe_speed(11.1, leader, 11.1, speed_limit_mps=LIMIT, params=DEFAULT_GOVERNOR)
    wide = safe_speed(11.1, leader, 11.1, speed_limit_mps=LIMIT, params=FALLBACK_GOVERNOR)
    assert wide < normal


def test_governed_speed_looks_at_own_and_target_lane_only(mk):
    bsms = [mk.bsm("V1", 100.0, 2), mk.bsm("slow", 110.0, 3, speed_mps=5.0), mk.bsm("L1", 108.0, 1, speed_mps=2.0)]
    obs = mk.obs("V1", bsms)
    assert governed_speed(obs, mk.road4, 11.1) == pytest.approx(11.1)  # nobody ahead in Lane 2
    assert governed_speed(obs, mk.road4, 11.1, target_lane=3) < 8.0  # the slow car in Lane 3 governs
    assert governed_speed(obs, mk.road4, 11.1, target_lane=3) == governed_speed(obs, mk.road4, 11.1, target_lane=3)
