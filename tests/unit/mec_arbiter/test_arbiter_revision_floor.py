"""A revision never has the requester drive slower than min(its speed, a share of the limit) to open or meet a gap."""

from __future__ import annotations

from mec_arbiter.domain import ArbiterLimits, revise
from mec_arbiter.domain.replay import limits_from

SLOW_MPS = 8.3  # dense traffic, below the limit (13.89 m/s): the floor is 0.55 x 13.89 = 7.64 m/s


def _boxed_lane_change(build):
    """V1 in lane 1 asks for lane 2 now; V2 is level there and V3 22 m ahead of V2, so the only gap is behind V2.

    Dropping back behind V2 is what a crawl does: the cheapest solo revision slows V1 by 4 m/s for seconds.
    """
    bsms = (build.bsm("V1", 1, 100.0, SLOW_MPS), build.bsm("V2", 2, 101.0, SLOW_MPS),
            build.bsm("V3", 2, 123.0, SLOW_MPS))
    req = build.request("V1", build.plan((2, SLOW_MPS, 2.5), (2, SLOW_MPS, 2.0)), lane=1, x_m=100.0,
                        speed_mps=SLOW_MPS, horizon_s=4.5)
    return req, build.context(bsms=bsms, effective_step=2)


def _lowest_speed(plan) -> float:
    return min(p.speed_mps for p in plan.primitives)


def test_a_revision_never_slows_a_vehicle_below_the_floor(build):
    req, ctx = _boxed_lane_change(build)
    floor = ArbiterLimits().revision_floor_mps(ctx.road.speed_limit_mps, SLOW_MPS)
    assert 7.6 < floor < SLOW_MPS
    without = revise(req, ctx, ArbiterLimits(revision_floor_share=0.0))
    assert without.best is not None and _lowest_speed(without.best.plan) < floor - 1.0  # what it did before
    with_floor = revise(req, ctx, ArbiterLimits())
    tried = [f.plan for f in with_floor.finalists]
    assert all(_lowest_speed(p) >= floor - 1e-6 for p in tried)
    if with_floor.best is not None:
        assert _lowest_speed(with_floor.best.plan) >= floor - 1e-6


def test_the_floor_is_the_vehicles_own_speed_when_it_is_already_slower():
    limits = ArbiterLimits()
    assert limits.revision_floor_mps(13.8889, 5.0) == 5.0  # never made slower still
    assert abs(limits.revision_floor_mps(13.8889, 11.1) - 0.55 * 13.8889) < 1e-9
    assert ArbiterLimits(revision_floor_share=0.0).revision_floor_mps(13.8889, 11.1) == 0.0


def test_records_decided_before_the_floor_are_re_decided_without_it():
    assert limits_from({}).revision_floor_share == 0.0
    assert limits_from({"revision_floor_share": 0.55}).revision_floor_share == 0.55
