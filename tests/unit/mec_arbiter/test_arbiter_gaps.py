"""Arbiter core: gap-aligned revisions meet a gap of the next lane read off the predicted traffic."""

from __future__ import annotations

from mec_arbiter.domain import ArbiterLimits, check, start_state
from mec_arbiter.domain.gaps import AIM_INSIDE_M, PREDICTION_DRIFT_MPS, AlignBounds, gap_alignments
from mec_arbiter.domain.occupancy import speed_profile, steps
from mec_arbiter.domain.validator import build_traffic, rules_of

V = 11.1111
PLATOON_X_M = (38.0, 70.0, 102.0, 134.0)  # lane 2, 32 m apart: one car's headway rule leaves a 3.4 m window


def _platoon(build, ego_x_m: float):
    return (build.bsm("V1", 1, ego_x_m), *(build.bsm(f"P{i}", 2, x) for i, x in enumerate(PLATOON_X_M)))


def test_each_alignment_ends_inside_a_gap_the_headway_rule_admits(build):
    limits = ArbiterLimits()
    ctx = build.context(bsms=_platoon(build, 78.0))
    traffic = build_traffic(ctx, limits, "V1", 0, 80)
    rules = rules_of(limits)
    dynamics = limits.dynamics(4.0)
    aligns = gap_alignments(traffic, 2, AlignBounds(78.0, V, 13.8889, 3.0, 6.0, 0.1), rules, dynamics)
    assert aligns, "a platoon with 32 m spacing has gaps to meet"
    need_m = rules.vehicle_length_m + rules.min_headway_s * V + rules.margin_m
    for a in aligns:
        n = steps(a.hold_s, 0.1)
        x_end = 78.0 + speed_profile(V, [(a.speed_mps, n)], 0.1, dynamics)[1][-1]
        behind = max(x + V * a.hold_s for x in PLATOON_X_M if x + V * a.hold_s < x_end)
        ahead = min(x + V * a.hold_s for x in PLATOON_X_M if x + V * a.hold_s > x_end)
        lo, hi = behind + need_m, ahead - need_m
        inside = min(AIM_INSIDE_M + PREDICTION_DRIFT_MPS * a.hold_s, (hi - lo) / 2)  # or the middle of a narrow gap
        assert lo + inside - 0.05 <= x_end <= hi - inside + 0.05  # up to the solver's tolerance
        assert abs(a.speed_mps - V) <= 3.0 * a.hold_s + 1e-9  # drivable within the intent's acceleration
        assert a.gap_speed_mps == V
    shifts = [abs(a.shift_m) for a in aligns]
    assert shifts == sorted(shifts) or max(shifts) - min(shifts) < 0.1  # least deviation first


def test_a_change_into_a_dense_platoon_is_revised_to_meet_its_gap_not_refused(build):
    # Blind variants change lanes at their own offset speed and drift out of a 3.4 m window while changing;
    # delays at the same speed never move the vehicle relative to the platoon.
    bsms = _platoon(build, 78.0)
    req = build.request("V1", build.plan((2, V, 2.5), (2, V, 2.0)), lane=1, x_m=78.0, horizon_s=4.5)
    arb = build.arbiter(bsms=bsms)
    ((decision, _record),) = arb.decide_batch([req], decided_step=1)
    assert decision.kind == "PLAN", decision.rationale
    assert "to meet the gap at P1, P2 in lane 2" in decision.rationale
    plan = decision.approved_plan
    assert plan.primitives[-1].target_lane == 2
    # the approved plan passes the validator on its own, from where the vehicle starts it
    ctx = build.context(bsms=bsms, decided_step=1, effective_step=decision.effective_step)
    intent = req.intent.model_copy(update={"horizon_s": plan.duration_s})  # a revision may outlast the horizon
    approved = req.model_copy(update={"plan": plan, "intent": intent})
    assert start_state(approved, ctx).lane == 1
    assert check(approved, ctx, ArbiterLimits()).verdict.ok


def test_a_keep_lane_request_gets_no_gap_candidates(build):
    # no lane change: nothing to align with, the search is the blind one
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("V2", 1, 106.0, speed_mps=8.0))
    req = build.request("V1", build.plan((1, V, 3.0)), lane=1, x_m=100.0, horizon_s=3.0)
    arb = build.arbiter(bsms=bsms)
    ((decision, _record),) = arb.decide_batch([req], decided_step=1)
    assert "meet the gap" not in decision.rationale


def test_kept_alignments_are_those_made_afresh_for_each_traffic(build):
    """The per-hold memo gives what no memo gives, whichever traffic comes first, and is used when it can be."""
    limits = ArbiterLimits()
    rules, dynamics = rules_of(limits), limits.dynamics(4.0)
    bounds = AlignBounds(78.0, V, 13.8889, 3.0, 6.0, 0.1)
    platoon = build_traffic(build.context(bsms=_platoon(build, 78.0)), limits, "V1", 0, 80)
    # the same platoon with its second car 1.5 m further on and 1 m/s slower: other gaps at every hold
    moved = _platoon(build, 78.0)
    moved = (*moved[:2], build.bsm("P1", 2, PLATOON_X_M[1] + 1.5, V - 1.0), *moved[3:])
    other = build_traffic(build.context(bsms=moved), limits, "V1", 0, 80)
    afresh = [gap_alignments(t, 2, bounds, rules, dynamics) for t in (platoon, other)]
    assert afresh[0] != afresh[1]
    memo: dict = {}
    for _ in range(2):
        assert [gap_alignments(t, 2, bounds, rules, dynamics, memo=memo) for t in (platoon, other)] == afresh
    assert memo and all(isinstance(found, list) for found in memo.values())
