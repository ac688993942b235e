"""Arbiter core: occupancy of plans (lane changes, bounded acceleration) and of constant-speed states."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain import LANE_CHANGE_S, first_conflict, plan_occupancy, state_occupancy

DT = 0.1


def _lanes(occ):
    return [s.lanes for s in occ.samples]


def test_lane_change_occupies_both_lanes_for_lane_change_s_then_the_new_lane(build):
    occ = plan_occupancy(build.plan((2, 11.0, 6.0)), 100.0, 1, 11.0, 0.0, DT, 6.0)
    lanes = _lanes(occ)
    both = [i for i, lanes_i in enumerate(lanes) if lanes_i == frozenset({1, 2})]
    assert both == list(range(round(LANE_CHANGE_S / DT)))  # from t=0 up to (not incl.) t=LANE_CHANGE_S
    assert all(lanes_i == frozenset({2}) for lanes_i in lanes[len(both) :])
    assert len(occ) == round(6.0 / DT) + 1


def test_sample_times_are_absolute_on_the_step_grid(build):
    occ = plan_occupancy(build.plan((1, 11.0, 2.0)), 0.0, 1, 11.0, 1.5, DT, 6.0)
    times = [s.t_s for s in occ.samples]
    assert times[0] == pytest.approx(1.5)
    assert times[-1] == pytest.approx(3.5)
    assert np.allclose(np.diff(times), DT)


def test_consecutive_lane_changes_are_sequential(build):
    p = build.plan((2, 11.0, 4.0), (3, 11.0, 4.0), (4, 11.0, 4.0))
    occ = plan_occupancy(p, 0.0, 1, 11.0, 0.0, DT, 6.0)
    lanes = _lanes(occ)
    assert lanes[20] == {1, 2} and lanes[60] == {2, 3} and lanes[100] == {3, 4} and lanes[120] == {4}


def test_lane_change_still_running_when_the_plan_ends_extends_the_occupancy(build):
    occ = plan_occupancy(build.plan((2, 11.0, 1.0)), 0.0, 1, 11.0, 0.0, DT, 6.0)
    assert occ.samples[-1].t_s == pytest.approx(LANE_CHANGE_S)
    assert occ.samples[-1].lanes == {2}
    assert occ.samples[-2].lanes == {1, 2}


def test_speed_moves_toward_target_within_the_accel_limit(build):
    occ = plan_occupancy(build.plan((1, 0.0, 5.0)), 0.0, 1, 12.0, 0.0, DT, 6.0)
    dv = np.diff(occ.speed_mps)
    assert np.all(np.abs(dv) <= 6.0 * DT + 1e-9)
    assert occ.speed_mps[-1] == pytest.approx(0.0)
    assert occ.samples[-1].s_m == pytest.approx(12.0**2 / (2 * 6.0), rel=1e-6)  # braking distance v^2 / 2a


def test_lower_accel_limit_takes_longer(build):
    slow = plan_occupancy(build.plan((1, 13.0, 3.0)), 0.0, 1, 10.0, 0.0, DT, 2.0)
    assert slow.speed_mps[10] == pytest.approx(12.0)  # 1 s at 2 m/s^2
    assert slow.speed_mps[-1] == pytest.approx(13.0)
    assert np.all(np.diff(slow.speed_mps) <= 2.0 * DT + 1e-9)


def test_state_occupancy_is_constant_speed_in_the_current_lane(build):
    b = build.bsm("V2", lane=3, x_m=40.0, speed_mps=10.0, step=5)
    occ = state_occupancy(b, horizon_s=3.0, dt_s=DT)
    assert occ.samples[0].t_s == pytest.approx(0.5)
    assert occ.samples[-1].t_s == pytest.approx(3.5)
    assert occ.samples[-1].s_m == pytest.approx(70.0)
    assert {s.lanes for s in occ.samples} == {frozenset({3})}


def test_first_conflict_needs_a_shared_lane_and_a_short_gap(build):
    a = state_occupancy(build.bsm("A", 2, 100.0, 10.0), 2.0, DT)
    behind_same_lane = state_occupancy(build.bsm("B", 2, 97.0, 10.0), 2.0, DT)
    closing_in = state_occupancy(build.bsm("C", 2, 80.0, 15.0), 5.0, DT)
    other_lane = state_occupancy(build.bsm("D", 3, 100.0, 10.0), 2.0, DT)
    hit = first_conflict(a, behind_same_lane, 5.0)
    assert hit is not None and hit.lane == 2 and hit.gap_m == pytest.approx(3.0) and hit.t_s == pytest.approx(0.0)
    assert first_conflict(a, other_lane, 5.0) is None
    later = first_conflict(a, closing_in, 5.0)  # gap 20 m closing at 5 m/s: below 5 m after > 3 s
    assert later is None  # a ends at t=2 s, before the gap closes
    long_a = state_occupancy(build.bsm("A", 2, 100.0, 10.0), 5.0, DT)
    later = first_conflict(long_a, closing_in, 5.0)
    assert later is not None and later.t_s == pytest.approx(3.1)


def test_speed_profile_matches_a_step_by_step_reference(build):
    p = build.plan((1, 13.0, 1.5), (2, 4.0, 0.7), (2, 9.0, 3.0), (3, 9.0, 0.3))
    occ = plan_occupancy(p, 10.0, 1, 11.0, 0.0, DT, 6.0)
    v, s = [11.0], [10.0]
    targets = [13.0] * 15 + [4.0] * 7 + [9.0] * 30 + [9.0] * (len(occ) - 1 - 52)
    for target in targets:  # the definition: move toward the target by at most a*dt per step
        v_next = v[-1] + max(-0.6, min(0.6, target - v[-1]))
        s.append(s[-1] + 0.5 * (v[-1] + v_next) * DT)
        v.append(v_next)
    assert np.allclose(occ.speed_mps, v) and np.allclose(occ.s_m, s)
    # Lane 3 is asked for at 5.2 s while the 1 -> 2 change (1.5-5.5 s) still runs: it runs 5.5-9.5 s,
    # past the plan's 5.5 s, and the occupancy lasts until it ends.
    assert len(occ) == 95 + 1
    assert occ.lanes_at(54) == {1, 2} and occ.lanes_at(55) == {2, 3} and occ.lanes_at(95) == {3}
