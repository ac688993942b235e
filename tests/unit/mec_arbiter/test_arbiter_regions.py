"""MEC regions in the arbiter core: the boundary plans it hands over, and what D does with a neighbour's."""

from __future__ import annotations

from mec_arbiter.domain import ArbiterLimits, RulesReasoner
from mec_arbiter.service import ArbiterService
from mindcavs_proto import RegionsSpec, load_scenario

V = 11.1111
BOUNDARY_M = 195.0
REGIONS = RegionsSpec(names=("r1", "r2"), boundaries_m=(BOUNDARY_M,), overlap_m=50.0)


def _run(build):
    spec = load_scenario("S1").model_copy(update={"regions": REGIONS})
    return build.run_info(scenario=spec)


def _arbiter(build, region: str, bsms):
    arb = ArbiterService(f"mec-{region}", RulesReasoner(), ArbiterLimits(), config_version="test", region=region)
    run = _run(build)
    arb.start_run(run)
    arb.on_tick(build.tick(0, bsms, run=run))
    return arb


def _merge_across_the_boundary(build):
    """V1 in lane 1 just before the boundary (region r1), V2 in lane 3 just past it (r2), 8 m apart: both ask
    for lane 2 in the same step. Either alone may go; both in lane 2 is an 8 m headway."""
    bsms = (build.bsm("V1", 1, BOUNDARY_M - 5.0), build.bsm("V2", 3, BOUNDARY_M + 3.0))
    v1 = build.request("V1", build.plan((2, V, 6.0)), lane=1, x_m=BOUNDARY_M - 5.0)
    v2 = build.request("V2", build.plan((2, V, 6.0)), lane=3, x_m=BOUNDARY_M + 3.0)
    return bsms, v1, v2


def test_a_conflict_that_spans_the_boundary_is_caught_by_the_region_that_decides_second(build):
    bsms, v1, v2 = _merge_across_the_boundary(build)
    west, east = _arbiter(build, "r1", bsms), _arbiter(build, "r2", bsms)
    ((d1, _),) = west.decide_batch([v1], decided_step=1)
    assert d1.kind == "ACK"
    handed = west.core.boundary_plans()
    assert [a.vehicle_id for a, _ in handed] == ["V1"]
    east.core.take_handover("r1", handed)
    ((d2, _),) = east.decide_batch([v2], decided_step=1)
    assert d2.kind == "PLAN" and "conflict with the approved plan of V1 in lane 2" in d2.rationale
    # without the handover the second region approves a plan that conflicts with the first's
    alone = _arbiter(build, "r2", bsms)
    ((blind, _),) = alone.decide_batch([v2], decided_step=1)
    assert blind.kind == "ACK"


def test_only_own_plans_that_reach_a_neighbour_are_handed_over(build):
    far_m = BOUNDARY_M - 400.0  # its 6 s at 11 m/s end ~330 m before the boundary: beyond the 50 m overlap
    bsms = (build.bsm("V1", 1, BOUNDARY_M - 20.0), build.bsm("V3", 2, far_m), build.bsm("V2", 3, BOUNDARY_M + 3.0))
    west, east = _arbiter(build, "r1", bsms), _arbiter(build, "r2", bsms)
    west.decide_batch([build.request("V1", build.plan((1, V, 6.0)), lane=1, x_m=BOUNDARY_M - 20.0),
                       build.request("V3", build.plan((2, V, 6.0)), lane=2, x_m=far_m)], decided_step=1)
    assert [a.vehicle_id for a, _ in west.core.boundary_plans()] == ["V1"]
    east.core.take_handover("r1", west.core.boundary_plans())
    assert east.core.is_foreign("V1") and "V1" in east.db
    assert east.core.boundary_plans() == ()  # a handed plan is never handed on (or back)


def test_a_plan_missing_from_the_next_set_leaves_d_and_a_later_own_plan_is_kept(build):
    bsms, v1, v2 = _merge_across_the_boundary(build)
    west, east = _arbiter(build, "r1", bsms), _arbiter(build, "r2", bsms)
    west.decide_batch([v1], decided_step=1)
    east.core.take_handover("r1", west.core.boundary_plans())
    assert "V1" in east.db
    east.core.take_handover("r1", ())  # V1's plan ended or was replaced there
    assert "V1" not in east.db and not east.core.is_foreign("V1")
    # V1 crossed and asked r2 for a new plan: r1's older plan for it, handed again, does not replace it
    east.core.take_handover("r1", west.core.boundary_plans())
    later = build.request("V1", build.plan((1, V, 4.0)), lane=1, x_m=BOUNDARY_M - 5.0, step=5, request_id="V1-5")
    ((d, _),) = east.decide_batch([later], decided_step=6)
    assert d.kind in ("ACK", "PLAN") and not east.core.is_foreign("V1")
    east.core.take_handover("r1", west.core.boundary_plans())
    assert east.db.get("V1").request_id == "V1-5"


def test_handed_plans_are_not_journaled_and_their_vehicles_are_never_asked_to_yield(build):
    bsms, v1, _ = _merge_across_the_boundary(build)
    west, east = _arbiter(build, "r1", bsms), _arbiter(build, "r2", bsms)
    west.decide_batch([v1], decided_step=1)
    east.core.take_handover("r1", west.core.boundary_plans())
    assert [p.active.vehicle_id for p in east.snapshot_entry().plans] == []
    assert [p.active.vehicle_id for p in west.snapshot_entry().plans] == ["V1"]
    context = east.context(decided_step=1, ack_effective_step=2)
    east.core._batch_vehicles = frozenset()
    assert "V1" in east.core._not_yielding(context, decided_step=1)


def test_without_regions_nothing_is_handed_over_or_taken(build):
    bsms, v1, _ = _merge_across_the_boundary(build)
    arb = build.arbiter(bsms=bsms)
    arb.decide_batch([v1], decided_step=1)
    assert arb.core.boundary_plans() == () and arb.core.neighbour_regions == ()
    arb.core.take_handover("r2", ())
    assert "V1" in arb.db


def test_a_plan_within_a_rules_reach_of_the_boundary_is_handed_over_even_with_a_smaller_overlap(build):
    tight = REGIONS.model_copy(update={"overlap_m": 1.0})
    spec = load_scenario("S1").model_copy(update={"regions": tight})
    run = build.run_info(scenario=spec)
    standing_x_m = BOUNDARY_M - 15.0  # 15 m short of the boundary, standing: a headway rule reaches ~21 m
    bsms = (build.bsm("V1", 1, standing_x_m, speed_mps=0.0),)
    west = ArbiterService("mec-r1", RulesReasoner(), ArbiterLimits(), config_version="test", region="r1")
    west.start_run(run)
    west.on_tick(build.tick(0, bsms, run=run))
    west.decide_batch([build.request("V1", build.plan((1, 0.0, 3.0)), lane=1, x_m=standing_x_m, speed_mps=0.0)],
                      decided_step=1)
    assert [a.vehicle_id for a, _ in west.core.boundary_plans()] == ["V1"]


def test_each_regions_desk_sees_only_the_requests_sent_to_it_and_one_region_sees_them_all(build):
    from types import SimpleNamespace

    from mec_arbiter.node import ArbiterNode

    tick = build.tick(5, (), requests_closed=("V1-4", "V2-4", "V3-4"), requests_closed_regions=("r1", "r2", "r1"))
    node = object.__new__(ArbiterNode)  # only the filter: no session is needed for it
    node.settings = SimpleNamespace(mec_region="r1")
    own = node._own_requests(tick)
    assert own.requests_closed == ("V1-4", "V3-4") and own.requests_closed_regions == ()
    node.settings = SimpleNamespace(mec_region="r2")
    assert node._own_requests(tick).requests_closed == ("V2-4",)
    node.settings = SimpleNamespace(mec_region=None)  # the road's one arbiter decides every request
    assert node._own_requests(tick) is tick


def test_a_set_is_kept_per_run_and_region_a_newer_or_restarted_one_replaces_it_and_a_mislabelled_one_is_refused():
    import threading
    from types import SimpleNamespace

    from mec_arbiter.domain.admission import Refusals
    from mec_arbiter.node import ArbiterNode
    from mindcavs_proto import BoundaryPlans, Keys

    node = object.__new__(ArbiterNode)
    node.settings = SimpleNamespace(mec_region="r1")
    node._lock, node.refusals = threading.Lock(), Refusals()
    node._handover_cond, node._handed, node._neighbour_mec = threading.Condition(), {}, {}
    node.handover_sets_received = 0
    key = Keys("r2").arbiter_handover()

    def put(step, region="r2", restarted=False):
        node._on_handover(BoundaryPlans(run_id="r", mec_id="mec-r2", region=region, step=step,
                                        restarted=restarted), key)

    put(7)
    put(5)  # older: ignored
    assert node._handed[("r", "r2")].step == 7
    put(3, restarted=True)  # what a restarted neighbour recovered stands, whatever its step
    assert node._handed[("r", "r2")].restarted and node._neighbour_mec == {"r2": "mec-r2"}
    put(9, region="r3")  # says it is r3's but came on r2's key
    assert node._handed[("r", "r2")].step == 3 and "handover_region_mismatch" in node.refusals.as_dict()
    node._on_handover(BoundaryPlans(run_id="r", mec_id="mec-r3", region="r2", step=10), key)  # r3's MEC for r2
    assert node._handed[("r", "r2")].step == 3 and node.refusals.as_dict()["handover_region_mismatch"] == 2
    node._on_handover(BoundaryPlans(run_id="r", mec_id="mec-r1", region="r1", step=8), Keys("r1").arbiter_handover())
    assert ("r", "r1") not in node._handed  # its own set, heard back on the wildcard


def test_an_arbiter_of_a_region_must_be_that_region_s_mec_or_it_exits_naming_both_settings(capsys):
    import pytest
    from mec_arbiter.settings import ArbiterSettings
    from mindcavs_proto.settings import load_settings

    assert ArbiterSettings(mec_region="r2", mec_id="mec-r2").served_region == "r2"
    assert ArbiterSettings(mec_id="edge-7").mec_id == "edge-7"  # one region for the road: any id
    with pytest.raises(SystemExit) as exited:
        load_settings(ArbiterSettings, "mec-arbiter", mec_region="r2", mec_id="mec-1")
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "ARBITER_MEC_ID 'mec-1' cannot serve ARBITER_MEC_REGION 'r2'" in err and "'mec-r2'" in err
