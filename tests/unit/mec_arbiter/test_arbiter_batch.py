"""Arbiter core: batches in priority order, the validator's last word (Alg. 1), D bookkeeping, status."""

from __future__ import annotations

import pytest
from mec_arbiter.domain import VALIDATOR_SUFFIX, NoRunError, Proposal, RulesReasoner
from mindcavs_proto import AckDecision, PlanDecision

V = 11.1111


def _merging_pair(build, v2_emergency=False):
    """V1 in lane 1 and V2 in lane 3, V2 8 m ahead, both asking for lane 2 in the same step.

    Either alone may go (8.9 m Euclidean to the other in the outer lane); both in lane 2 is an 8 m headway.
    """
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 108.0))
    v1 = build.request("V1", build.plan((2, V, 6.0)), lane=1, x_m=100.0)
    v2 = build.request("V2", build.plan((2, V, 6.0)), lane=3, x_m=108.0, emergency=v2_emergency)
    return bsms, v1, v2


@pytest.mark.parametrize("first", ["V1", "V2"])
def test_conflicting_requests_of_one_step_higher_priority_wins_for_both_input_orders(build, first):
    bsms, v1, v2 = _merging_pair(build)
    arb = build.arbiter(bsms=bsms)
    batch = [v1, v2] if first == "V1" else [v2, v1]
    results = arb.decide_batch(batch, decided_step=1)
    (d1, _), (d2, _) = results
    assert (d1.vehicle_id, d1.kind) == ("V1", "ACK")  # same time: the smaller vehicle id wins
    assert isinstance(d1, AckDecision) and d1.approved_plan == v1.plan
    # V2 may not take lane 2 beside V1 as proposed; it gets a revision around V1's approved plan
    assert (d2.vehicle_id, d2.kind) == ("V2", "PLAN")
    assert isinstance(d2, PlanDecision) and d2.approved_plan != v2.plan
    assert d2.verdict.ok  # the verdict is the validator's on the approved (revised) plan
    assert "conflict with the approved plan of V1 in lane 2" in d2.rationale and d2.rationale.startswith("revised:")
    assert arb.db.get("V1").plan == v1.plan and arb.db.get("V2").plan == d2.approved_plan


def test_emergency_request_is_decided_first(build):
    bsms, v1, v2 = _merging_pair(build, v2_emergency=True)
    results = build.arbiter(bsms=bsms).decide_batch([v1, v2], decided_step=1)
    assert [(d.vehicle_id, d.kind) for d, _ in results] == [("V2", "ACK"), ("V1", "PLAN")]
    assert "conflict with the approved plan of V2" in results[1][0].rationale


def test_approved_plan_enters_d_starting_at_the_effective_step(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    req = build.request("V1", build.plan((2, V, 6.0)), lane=1, x_m=100.0)
    ((decision, _),) = arb.decide_batch([req], decided_step=1)
    assert decision.kind == "ACK" and decision.effective_step >= 2
    active = arb.db.get("V1")
    assert active.request_id == req.request_id and active.start_step == decision.effective_step
    assert active.start_lane == 1 and active.start_sim_time_s == pytest.approx(decision.effective_step * 0.1)
    assert active.start_x_m == pytest.approx(100.0 + V * decision.effective_step * 0.1)  # BSM at step 0


def test_fcfs_mode_never_revises(build):
    bsms, v1, v2 = _merging_pair(build)
    run = build.run_info().model_copy(update={"mode": "fcfs"})
    results = build.arbiter(run=run, bsms=bsms).decide_batch([v1, v2], decided_step=1)
    kinds = sorted(d.kind for d, _ in results)
    assert kinds == ["ACK", "NACK"]
    (nack,) = [d for d, _ in results if d.kind == "NACK"]
    assert "FCFS: no revision" in nack.rationale


def test_nack_is_recorded_as_a_rejection_and_keeps_the_previous_plan(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    arb.decide_batch([build.request("V1", build.plan((1, V, 6.0)), lane=1, x_m=100.0)], decided_step=1)
    bad = build.request("V1", build.plan((3, V, 6.0)), lane=1, x_m=100.0, step=1, request_id="V1-bad")
    ((decision, _),) = arb.decide_batch([bad], decided_step=2)
    assert decision.kind == "NACK" and "more than one lane" in decision.rationale
    assert arb.db.get("V1").request_id == "V1-0"
    assert [r.request_id for r in arb.db.rejections] == ["V1-bad"]


class _AlwaysApprove:
    """A reasoner that approves everything (like an over-eager LLM): the validator must still refuse."""

    name = "always"

    def __init__(self, revised=None):
        self.revised = revised

    def propose(self, request, context, limits):
        if self.revised is not None:
            return Proposal(kind="PLAN", plan=self.revised, rationale="revised by test")
        return Proposal(kind="ACK", plan=request.plan, rationale="looks fine to me")


def test_validator_overrides_an_unsafe_ack_to_nack(build):
    bsms, v1, v2 = _merging_pair(build)
    arb = build.arbiter(bsms=bsms, reasoner=_AlwaysApprove())
    (d1, _), (d2, r2) = arb.decide_batch([v1, v2], decided_step=1)
    assert d1.kind == "ACK"
    assert d2.kind == "NACK" and d2.rationale.startswith("looks fine to me" + VALIDATOR_SUFFIX + ": conflict with")
    assert d2.verdict.conflicts_with == ("V1",) and d2.reasoner == "always" and r2.approved_plan is None


def test_a_valid_plan_revision_is_a_plan_decision_with_the_plan_latency(build):
    revised = build.plan((1, 10.0, 6.0))
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),), reasoner=_AlwaysApprove(revised=revised))
    ((decision, record),) = arb.decide_batch([build.request("V1", build.plan((2, V, 6.0)), 1, 100.0)], decided_step=1)
    assert isinstance(decision, PlanDecision) and decision.approved_plan == revised
    assert decision.modelled_latency_s == pytest.approx(0.690, abs=0.031)
    assert decision.effective_step == 1 + round(decision.modelled_latency_s / 0.1)
    assert record.approved_plan == revised and arb.db.get("V1").plan == revised


def test_an_invalid_plan_revision_is_refused(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),), reasoner=_AlwaysApprove(revised=build.plan((1, 30.0, 6.0))))
    ((decision, _),) = arb.decide_batch([build.request("V1", build.plan((1, V, 6.0)), 1, 100.0)], decided_step=1)
    assert decision.kind == "NACK" and VALIDATOR_SUFFIX in decision.rationale
    assert "exceeds the speed limit" in decision.verdict.reasons[0]


def test_ticks_expire_finished_plans_and_drop_vehicles_that_left(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 100.0)))
    v1 = build.request("V1", build.plan((1, V, 2.0)), lane=1, x_m=100.0)
    v2 = build.request("V2", build.plan((3, V, 20.0)), lane=3, x_m=100.0)
    arb.decide_batch([v1, v2], decided_step=1)
    end = arb.db.end_step("V1")
    both = (build.bsm("V1", 1, 120.0, step=end), build.bsm("V2", 3, 120.0, step=end))
    arb.on_tick(build.tick(end, both))
    assert arb.db.get("V1") is not None  # still running at its last step
    arb.on_tick(build.tick(end + 1, both))
    assert arb.db.get("V1") is None and arb.db.get("V2") is not None
    arb.on_tick(build.tick(end + 2, both[:1]))  # V2 is gone from the region
    assert len(arb.db) == 0


def test_status_counts_per_run_and_start_run_resets_d_but_not_the_audit_sequence(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    arb.decide_batch([build.request("V1", build.plan((1, V, 4.0)), 1, 100.0)], decided_step=1)
    arb.decide_batch([build.request("V1", build.plan((3, V, 4.0)), 1, 100.0, request_id="x")], decided_step=2)
    status = arb.status()
    assert status.run_id == "r1" and status.decisions == {"ACK": 1, "PLAN": 0, "NACK": 1} and status.active_plans == 1
    arb.start_run(build.run_info("r2"))
    assert len(arb.db) == 0 and arb.next_seq == 2
    assert arb.status().decisions == {"ACK": 0, "PLAN": 0, "NACK": 0}
    assert arb.status("r1").decisions["ACK"] == 1 and arb.status("r1").active_plans == 0


def test_reject_nacks_outside_the_batch_with_a_record(build):
    arb = build.arbiter()
    req = build.request("V1", build.plan((1, V, 4.0)), 1, 100.0, step=3)
    decision, record = arb.reject(req, "no tick listed it", decided_step=4)
    assert decision.kind == "NACK" and decision.reasoner == "arbiter"
    assert decision.modelled_latency_s == 0.335  # nominal: no draw from the seeded stream
    assert decision.effective_step == 4 + round(0.335 / 0.1)
    assert record.kind == "NACK" and record.seq == 0 and "no tick listed it" in record.rationale


def test_a_batch_before_any_run_is_an_error(build):
    from mec_arbiter.domain import ArbiterLimits
    from mec_arbiter.service import ArbiterService

    arb = ArbiterService("mec-1", RulesReasoner(), ArbiterLimits(), "test")
    with pytest.raises(NoRunError):
        arb.decide_batch([build.request("V1", build.plan((1, V, 4.0)), 1, 100.0)], decided_step=1)
