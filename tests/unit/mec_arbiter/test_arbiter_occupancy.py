"""Arbiter core: occupancy of plans (the world's speed controller, lane changes, lateral span) and of states."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain import Dynamics, plan_occupancy, state_occupancy
from mindcavs_proto import LANE_CHANGE_S, MAX_ACCEL_MPS2

DT = 0.1
DYN = Dynamics()


def _lanes(occ):
    return [s.lanes for s in occ.samples]


def _reference(v0, targets, dt=DT, tau=0.6, a_max=MAX_ACCEL_MPS2, substeps=2):
    """The world's controller written out step by step: a = clip((target - v) / tau), forward Euler."""
    h = dt / substeps
    v, x, vs, xs = v0, 0.0, [v0], [0.0]
    for target in targets:
        for _ in range(substeps):
            a = min(a_max, max(-a_max, (target - v) / tau))
            x += v * h
            v += a * h
        vs.append(v)
        xs.append(x)
    return np.array(vs), np.array(xs)


def test_lane_change_occupies_both_lanes_for_lane_change_s_then_the_new_lane(build):
    occ = plan_occupancy(build.plan((2, 11.0, 6.0)), 100.0, 1, 11.0, 0.0, DT)
    lanes = _lanes(occ)
    both = [i for i, lanes_i in enumerate(lanes) if lanes_i == frozenset({1, 2})]
    assert LANE_CHANGE_S == 2.5
    assert both == list(range(round(LANE_CHANGE_S / DT)))  # from t=0 up to (not incl.) t=LANE_CHANGE_S
    assert all(lanes_i == frozenset({2}) for lanes_i in lanes[len(both) :])
    assert len(occ) == round(6.0 / DT) + 1


def test_lateral_position_spans_both_lane_centres_while_changing(build):
    occ = plan_occupancy(build.plan((2, 11.0, 4.0)), 0.0, 1, 11.0, 0.0, DT)
    mid = occ.samples[10]
    assert (mid.y_lo_m, mid.y_hi_m) == (0.0, 4.0)  # lane 1 centre y=0, lane 2 centre y=4
    end = occ.samples[-1]
    assert (end.y_lo_m, end.y_hi_m) == (4.0, 4.0)
    assert occ.base == (1, 1, 0.0, 0.0)  # where the vehicle is before the plan acts


def test_sample_times_are_absolute_on_the_step_grid(build):
    occ = plan_occupancy(build.plan((1, 11.0, 2.0)), 0.0, 1, 11.0, 1.5, DT)
    times = [s.t_s for s in occ.samples]
    assert times[0] == pytest.approx(1.5)
    assert times[-1] == pytest.approx(3.5)
    assert np.allclose(np.diff(times), DT)


def test_consecutive_lane_changes_are_sequential(build):
    p = build.plan((2, 11.0, 2.5), (3, 11.0, 2.5), (4, 11.0, 2.5))
    occ = plan_occupancy(p, 0.0, 1, 11.0, 0.0, DT)
    lanes = _lanes(occ)
    assert lanes[10] == {1, 2} and lanes[35] == {2, 3} and lanes[60] == {3, 4} and lanes[75] == {4}


def test_lane_change_still_running_when_the_plan_ends_extends_the_occupancy(build):
    occ = plan_occupancy(build.plan((2, 11.0, 1.0)), 0.0, 1, 11.0, 0.0, DT)
    assert occ.samples[-1].t_s == pytest.approx(LANE_CHANGE_S)
    assert occ.samples[-1].lanes == {2}
    assert occ.samples[-2].lanes == {1, 2}


def test_speed_follows_the_worlds_first_order_controller(build):
    p = build.plan((1, 13.0, 1.5), (1, 4.0, 0.7), (1, 9.0, 3.0), (1, 9.0, 0.3))
    occ = plan_occupancy(p, 10.0, 1, 11.0, 0.0, DT)
    targets = [13.0] * 15 + [4.0] * 7 + [9.0] * (len(occ) - 1 - 22)
    v, x = _reference(11.0, targets)
    assert np.allclose(occ.speed_mps, v, atol=1e-9)
    assert np.allclose(occ.s_m, 10.0 + x, atol=1e-9)


def test_a_lane_change_costs_the_measured_path_length(build):
    # the world's vehicle drives a longer path while changing lanes: 7.7 / v metres behind a straight model
    straight = plan_occupancy(build.plan((1, 11.0, 4.0)), 0.0, 1, 11.0, 0.0, DT)
    changing = plan_occupancy(build.plan((2, 11.0, 4.0)), 0.0, 1, 11.0, 0.0, DT)
    assert np.allclose(changing.speed_mps, straight.speed_mps)
    assert straight.s_m[-1] - changing.s_m[-1] == pytest.approx(7.7 / 11.0, abs=0.01)
    assert straight.s_m[3] - changing.s_m[3] == pytest.approx(7.7 / 11.0 * (1 - np.exp(-1.0)), abs=0.01)


def test_large_speed_changes_are_bounded_by_the_acceleration_limit(build):
    occ = plan_occupancy(build.plan((1, 0.0, 6.0)), 0.0, 1, 12.0, 0.0, DT)
    assert np.all(np.abs(np.diff(occ.speed_mps)) <= MAX_ACCEL_MPS2 * DT + 1e-9)
    v, x = _reference(12.0, [0.0] * 60)
    assert np.allclose(occ.speed_mps, v) and np.allclose(occ.s_m, x)
    assert occ.speed_mps[-1] == pytest.approx(0.0, abs=0.01)


def test_lower_acceleration_limit_takes_longer(build):
    slow = plan_occupancy(build.plan((1, 13.0, 3.0)), 0.0, 1, 10.0, 0.0, DT, Dynamics(accel_limit_mps2=2.0))
    v, _ = _reference(10.0, [13.0] * 30, a_max=2.0)
    assert np.allclose(slow.speed_mps, v)
    assert np.all(np.diff(slow.speed_mps) <= 2.0 * DT + 1e-9)


def test_state_occupancy_is_constant_speed_in_the_current_lane(build):
    b = build.bsm("V2", lane=3, x_m=40.0, speed_mps=10.0, step=5)
    occ = state_occupancy(b, horizon_s=3.0, dt_s=DT)
    assert occ.samples[0].t_s == pytest.approx(0.5)
    assert occ.samples[-1].t_s == pytest.approx(3.5)
    assert occ.samples[-1].s_m == pytest.approx(70.0)
    assert {s.lanes for s in occ.samples} == {frozenset({3})}
    assert {(s.y_lo_m, s.y_hi_m) for s in occ.samples} == {(8.0, 8.0)}


def test_state_of_a_vehicle_between_lanes_counts_in_both(build):
    b = build.bsm("V2", lane=2, x_m=40.0).model_copy(update={"y_m": 2.5})  # reports lane 2, body over lane 1 too
    occ = state_occupancy(b, horizon_s=1.0, dt_s=DT)
    assert occ.samples[0].lanes == {1, 2}
    assert (occ.samples[0].y_lo_m, occ.samples[0].y_hi_m) == (2.5, 4.0)


def test_window_cuts_and_extends_at_final_speed(build):
    occ = plan_occupancy(build.plan((1, 11.0, 1.0)), 0.0, 1, 11.0, 0.0, DT)
    w = occ.window(5, 30)
    assert w.start_step == 5 and w.end_step == 30
    assert w.s_m[0] == pytest.approx(occ.s_m[5])
    assert np.allclose(np.diff(w.s_m[6:]), 11.0 * DT)
