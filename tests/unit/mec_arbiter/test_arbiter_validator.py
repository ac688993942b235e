"""Arbiter core: the deterministic validator's well-formedness, feasibility and conflict checks."""

from __future__ import annotations

import re

import pytest
from mec_arbiter.domain import ArbiterLimits, validate
from mindcavs_proto import ExitSpec, RoadSpec

LIMITS = ArbiterLimits()
V = 11.1111


def _check(build, req, bsms=(), active_plans=(), road=None, effective_step=0):
    kwargs = {"road": road} if road is not None else {}
    ctx = build.context(bsms=bsms, active_plans=active_plans, effective_step=effective_step, **kwargs)
    return validate(req, ctx, LIMITS)


def test_plan_far_from_everyone_is_ok(build):
    req = build.request("V1", build.plan((2, V, 4.0), (2, V, 4.0)), lane=1, x_m=100.0)
    others = (build.bsm("V1", 1, 100.0), build.bsm("V2", 2, 300.0), build.bsm("V3", 4, 40.0))
    verdict = _check(build, req, bsms=others)
    assert verdict.ok, verdict.reasons
    assert verdict.reasons == () and verdict.conflicts_with == ()


def test_lane_outside_the_road_is_refused(build):
    req = build.request("V1", build.plan((4, V, 4.0), (5, V, 4.0)), lane=4, x_m=100.0)
    verdict = _check(build, req)
    assert not verdict.ok
    assert any("lane 5 is outside 1..4" in r for r in verdict.reasons), verdict.reasons


def test_exit_lane_is_a_lane_only_where_the_exit_exists(build):
    road = RoadSpec(lanes_count=4, speed_limit_mps=13.8889, exit=ExitSpec(start_x_m=400.0, length_m=200.0))
    at_exit = build.request("V1", build.plan((5, V, 4.0)), lane=4, x_m=410.0)
    assert _check(build, at_exit, road=road).ok
    too_early = build.request("V1", build.plan((5, V, 4.0)), lane=4, x_m=100.0)
    verdict = _check(build, too_early, road=road)
    assert not verdict.ok and "exit lane" in verdict.reasons[0]
    no_exit = _check(build, at_exit)  # the same plan on a road without an exit
    assert not no_exit.ok and "outside 1..4" in no_exit.reasons[0]


def test_more_than_one_lane_per_primitive_is_refused(build):
    req = build.request("V1", build.plan((3, V, 8.0)), lane=1, x_m=100.0)
    verdict = _check(build, req)
    assert not verdict.ok
    assert verdict.reasons == ("primitive 1: lane 1 -> 3 changes more than one lane at once",)


def test_speed_above_the_limit_is_refused(build):
    req = build.request("V1", build.plan((1, 11.5, 4.0), (1, 20.0, 6.0)), lane=1, x_m=100.0, max_accel_mps2=6.0)
    verdict = _check(build, req)
    assert not verdict.ok
    assert any("primitive 2: speed 20.00 m/s exceeds the speed limit 13.89 m/s" in r for r in verdict.reasons)


def test_speed_change_beyond_the_intents_accel_bound_is_refused(build):
    # 11.1 -> 13.8 m/s in 0.5 s needs 5.4 m/s^2; the intent allows 3.0.
    req = build.request("V1", build.plan((1, 13.8, 0.5), (1, 13.8, 3.0)), lane=1, x_m=100.0)
    verdict = _check(build, req)
    assert not verdict.ok
    assert "cannot accelerate" in verdict.reasons[0] and "> 3.00 m/s^2" in verdict.reasons[0]
    gentle = build.request("V1", build.plan((1, 13.8, 1.0), (1, 13.8, 3.0)), lane=1, x_m=100.0)
    assert _check(build, gentle).ok


def test_plan_longer_than_its_horizon_or_the_maximum_is_refused(build):
    long_plan = build.request("V1", build.plan((1, V, 10.0)), lane=1, x_m=100.0, horizon_s=5.0)
    verdict = _check(build, long_plan)
    assert not verdict.ok and "longer than the intent's horizon" in verdict.reasons[0]
    within_one_step = build.request("V1", build.plan((1, V, 5.1)), lane=1, x_m=100.0, horizon_s=5.0)
    assert _check(build, within_one_step).ok
    huge = build.request("V1", build.plan(*[(1, V, 10.0)] * 13), lane=1, x_m=100.0)
    verdict = _check(build, huge)
    assert not verdict.ok and any("maximum 120.0 s" in r for r in verdict.reasons)


def test_request_of_another_run_is_refused(build):
    req = build.request("V1", build.plan((1, V, 4.0)), lane=1, x_m=100.0, run_id="old-run")
    verdict = _check(build, req)
    assert not verdict.ok and "current run is 'r1'" in verdict.reasons[0]


def test_two_plans_merging_into_the_same_lane_at_the_same_s_conflict(build):
    # V2 (lane 3) already has an approved move to lane 2; V1 (lane 1, same x) now asks for lane 2 too.
    v2_plan = build.active("V2", build.plan((2, V, 6.0)), lane=3, x_m=100.0, start_step=0)
    req = build.request("V1", build.plan((2, V, 6.0)), lane=1, x_m=100.0)
    verdict = _check(build, req, bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 100.0)), active_plans=(v2_plan,))
    assert not verdict.ok
    assert verdict.conflicts_with == ("V2",)
    assert re.fullmatch(
        r"conflict with the approved plan of V2 in lane 2 at t=\+0\.0 s \(gap 0\.0 m < 5\.0 m\)", verdict.reasons[0]
    ), verdict.reasons


def test_conflict_with_a_vehicle_without_a_plan_uses_its_constant_speed_prediction(build):
    # V2 keeps lane 2 at 8 m/s, 20 m ahead; V1 at 11.1 m/s moving into lane 2 closes in.
    req = build.request("V1", build.plan((2, V, 8.0)), lane=1, x_m=100.0)
    verdict = _check(build, req, bsms=(build.bsm("V2", 2, 120.0, speed_mps=8.0),))
    assert not verdict.ok and verdict.conflicts_with == ("V2",)
    t_s = float(re.search(r"t=\+([0-9.]+) s", verdict.reasons[0]).group(1))
    required_m = 5.0 + 0.8 * V + 0.5  # vehicle length + headway x follower (V1) speed + margin
    # (+ the ~0.7 m the lane change's longer path costs V1)
    assert t_s == pytest.approx((20.0 - required_m) / (V - 8.0), abs=0.35)
    assert "lane 2" in verdict.reasons[0] and f"< {required_m:.1f} m" in verdict.reasons[0]


def test_same_speed_six_metres_behind_is_a_headway_conflict_but_not_a_d_safe_one(build):
    # S2's stagger: V2 6 m behind in lane 2 at the same speed never comes within d_safe, but a change
    # into lane 2 in front of it leaves a 1 m bumper gap at 40 km/h.
    req = build.request("V1", build.plan((2, V, 2.5), (3, V, 2.5), (4, V, 2.5)), lane=1, x_m=56.0)
    bsms = (build.bsm("V1", 1, 56.0), build.bsm("V2", 2, 50.0))
    verdict = _check(build, req, bsms=bsms)
    assert not verdict.ok and "headway 6.0 m < 14.4 m" in verdict.reasons[0]
    # by the paper's rule alone it passes (8 m: the three lane changes' longer path costs V1 ~2 m)
    paper_only = ArbiterLimits(min_headway_s=0.0, position_margin_m=0.0)
    req8 = build.request("V1", build.plan((2, V, 2.5), (3, V, 2.5), (4, V, 2.5)), lane=1, x_m=58.0)
    ctx = build.context(bsms=(build.bsm("V1", 1, 58.0), build.bsm("V2", 2, 50.0)))
    assert validate(req8, ctx, paper_only).ok


def test_passing_beside_a_vehicle_in_the_next_lane_is_a_euclidean_conflict(build):
    # V1 keeps lane 1 but speeds past V2 in lane 2 (4 m to the side): centre distance drops below d_safe.
    req = build.request("V1", build.plan((1, 13.8, 1.0), (1, 13.8, 9.0)), lane=1, x_m=100.0)
    verdict = _check(build, req, bsms=(build.bsm("V2", 2, 110.0),))
    assert not verdict.ok and verdict.conflicts_with == ("V2",)
    assert "centre distance" in verdict.reasons[0] and "< 5.5 m" in verdict.reasons[0]
    keep_pace = build.request("V1", build.plan((1, V, 10.0)), lane=1, x_m=100.0)
    assert _check(build, keep_pace, bsms=(build.bsm("V2", 2, 110.0),)).ok


def test_an_existing_short_headway_may_be_kept_or_widened_but_not_made_worse(build):
    # V1 already follows V2 at 9 m in lane 2 (below the 14.4 m headway): a plan cannot undo that.
    bsms = (build.bsm("V1", 2, 100.0), build.bsm("V2", 2, 109.0))
    keep = build.request("V1", build.plan((2, V, 5.0)), lane=2, x_m=100.0)
    assert _check(build, keep, bsms=bsms).ok
    widen = build.request("V1", build.plan((2, 8.0, 5.0)), lane=2, x_m=100.0)
    assert _check(build, widen, bsms=bsms).ok
    closer = build.request("V1", build.plan((2, 13.0, 5.0)), lane=2, x_m=100.0)
    verdict = _check(build, closer, bsms=bsms)
    assert not verdict.ok and "headway" in verdict.reasons[0]
    cut_in = build.request("V1", build.plan((1, V, 5.0)), lane=2, x_m=100.0)  # leaving the lane is fine
    assert _check(build, cut_in, bsms=bsms).ok


def test_start_state_is_the_bsm_extrapolated_to_the_effective_step(build):
    # At step 0 V2 is 30 m ahead in lane 2 at 8 m/s; V1 at 11.1 m/s. Starting 3 s later the gap is ~20.7 m
    # and a 3 s lane change closes it below the headway, which it would not have done from t=0.
    req = build.request("V1", build.plan((2, V, 3.0)), lane=1, x_m=100.0)
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("V2", 2, 130.0, speed_mps=8.0))
    assert _check(build, req, bsms=bsms, effective_step=0).ok
    late = _check(build, req, bsms=bsms, effective_step=30)
    assert not late.ok and late.conflicts_with == ("V2",)


def test_non_finite_numbers_and_schema_version_are_refused(build):
    req = build.request("V1", build.plan((1, V, 4.0)), lane=1, x_m=100.0)
    nan_obs = req.model_copy(update={"observation": req.observation.model_copy(update={"x_m": float("nan")})})
    verdict = _check(build, nan_obs)
    assert not verdict.ok and "non-finite" in verdict.reasons[0]
    bad_prim = build.plan((1, V, 4.0)).primitives[0].model_copy(update={"speed_mps": float("inf")})
    inf_plan = req.model_copy(update={"plan": req.plan.model_copy(update={"primitives": (bad_prim,)})})
    verdict = _check(build, inf_plan)
    assert not verdict.ok and "non-finite" in verdict.reasons[0]
    old = req.model_copy(update={"schema_version": 0})
    verdict = _check(build, old)
    assert not verdict.ok and "schema_version 0 is not supported" in verdict.reasons[0]


def test_too_many_primitives_are_refused(build):
    req = build.request("V1", build.plan(*[(1, V, 1.0)] * 6), lane=1, x_m=100.0)
    verdict = validate(req, build.context(), ArbiterLimits(max_primitives=5))
    assert not verdict.ok and "more than the maximum 5" in verdict.reasons[0]


def test_validation_is_deterministic(build):
    req = build.request("V1", build.plan((2, V, 6.0)), lane=1, x_m=100.0)
    bsms = (build.bsm("V2", 2, 103.0), build.bsm("V3", 2, 97.0))
    first = _check(build, req, bsms=bsms)
    assert first == _check(build, req, bsms=bsms)
    assert first.conflicts_with == ("V2", "V3")


def test_slowing_beside_a_connected_follower_one_lane_over_counts_on_it_staying_behind(build):
    # V2 (connected, no plan) is 4.5 m behind V1 in the next lane at the same speed. Predicted at constant
    # speed it would pass V1 level as soon as V1 slows; its safety filter keeps it in a side row instead.
    slow = build.request("V1", build.plan((2, 8.3, 3.0), (2, 8.3, 2.0)), lane=2, x_m=100.0)
    follower = build.bsm("V2", 3, 95.5)
    bsms = (build.bsm("V1", 2, 100.0), follower)
    assert _check(build, slow, bsms=bsms).ok
    # not for background traffic (IDM/MOBIL has no side rule), nor with the prediction switched off
    background = (bsms[0], follower.model_copy(update={"connected": False}))
    verdict = _check(build, slow, bsms=background)
    assert not verdict.ok and verdict.conflicts_with == ("V2",) and "centre distance" in verdict.reasons[0]
    ctx = build.context(bsms=bsms)
    assert not validate(slow, ctx, ArbiterLimits(side_follow=False)).ok
    # nor when V1 slows below the share of V2's speed at which V2's filter passes it
    crawl = build.request("V1", build.plan((2, 5.0, 3.0), (2, 5.0, 2.0)), lane=2, x_m=100.0, max_decel_mps2=6.0)
    assert not _check(build, crawl, bsms=bsms).ok
    # nor when V2 is level (within the lead: its filter treats V1 as level and may pass)
    level = (bsms[0], build.bsm("V2", 3, 99.0))
    assert not _check(build, slow, bsms=level).ok
    # held behind V1, V2 is right there: changing into its lane in front of it is a headway conflict
    cut_in = build.request("V1", build.plan((2, 8.3, 1.0), (3, 8.3, 2.5), (3, 8.3, 1.5)), lane=2, x_m=100.0)
    verdict = _check(build, cut_in, bsms=bsms)
    assert not verdict.ok and "headway" in verdict.reasons[0]
