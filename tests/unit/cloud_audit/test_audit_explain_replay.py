"""Unit tests of the pure explain (decision in force at t) and of the replay comparison."""

from __future__ import annotations

import pytest
from cloud_audit.domain.explain import explain
from cloud_audit.domain.replay import COMPARED_FIELDS, compare
from cloud_audit.samples import sample_frames, sample_records
from mindcavs_proto import AuditRecord, Plan, PlanPrimitive, make_decision, seal

DT = 0.1


def decision_record(seq: int, kind: str, step: int, effective_step: int, vehicle: str = "V2") -> AuditRecord:
    """A record of `kind` decided at `step`, taking effect at `effective_step` (templates from the samples)."""
    template = {"ACK": 0, "PLAN": 1, "NACK": 2}[kind]
    base = sample_records("run-1", 3)[template]
    return seal(
        base.model_copy(
            update={
                "seq": seq,
                "record_id": f"r{seq}",
                "request_id": f"q{seq}",
                "vehicle_id": vehicle,
                "step": step,
                "sim_time_s": round(step * DT, 9),
                "effective_step": effective_step,
                "rationale": f"{kind} at step {step}",
            }
        )
    )


def as_decision(record: AuditRecord, **changes):
    fields = dict(
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        mec_id=record.mec_id,
        decided_step=record.step,
        effective_step=record.effective_step,
        modelled_latency_s=0.3,
        rationale=record.rationale,
        reasoner=record.reasoner,
        verdict=record.verdict,
    )
    kind = changes.pop("kind", record.kind)
    fields.update(changes)
    approved_plan = fields.pop("approved_plan", record.approved_plan)
    return make_decision(kind=kind, approved_plan=approved_plan if kind != "NACK" else None, **fields)


def test_the_decision_in_force_is_the_latest_that_took_effect() -> None:
    ack = decision_record(0, "ACK", step=10, effective_step=14)  # in effect from 1.4 s, plan of 3 s
    nack = decision_record(1, "NACK", step=140, effective_step=142)  # refused at 14.0 s, in effect at 14.2 s
    frames = {f.step: f for f in sample_frames("run-1", 150)}

    before = explain("run-1", "V2", 1.0, DT, [nack, ack], frames[10])
    assert before.decision is None and before.plan_in_force is None
    assert [p.record_id for p in before.pending] == ["r0"]
    assert "no decision for V2 had taken effect" in before.summary

    during = explain("run-1", "V2", 2.0, DT, [nack, ack], frames[20])
    assert during.decision is not None and during.decision.record_id == "r0" and during.decision.kind == "ACK"
    assert during.plan_in_force is not None and during.plan_in_force.running
    assert (during.plan_in_force.since_s, during.plan_in_force.until_s) == (1.4, 4.4)

    told_to_wait = explain("run-1", "V2", 14.2, DT, [ack, nack], frames[142])
    assert told_to_wait.decision is not None and told_to_wait.decision.kind == "NACK"
    assert told_to_wait.rationale == "NACK at step 140"
    assert [p.vehicle_id for p in told_to_wait.conflicting_plans] == ["V9"]  # verdict.conflicts_with
    assert told_to_wait.plan_in_force is not None and not told_to_wait.plan_in_force.running
    assert told_to_wait.vehicle is not None and told_to_wait.vehicle.vehicle_id == "V2"
    assert told_to_wait.telemetry == frames[142]
    assert "refused (NACK" in told_to_wait.summary and "conflicts with V9" in told_to_wait.summary
    assert told_to_wait.decision.effective_time_s == pytest.approx(14.2)

    just_before = explain("run-1", "V2", 14.1, DT, [ack, nack], None)
    assert just_before.decision is not None and just_before.decision.kind == "ACK"
    assert [p.kind for p in just_before.pending] == ["NACK"]
    assert just_before.telemetry is None and just_before.vehicle is None


def test_a_revised_plan_is_explained_as_such() -> None:
    plan = decision_record(0, "PLAN", step=5, effective_step=12)
    out = explain("run-1", "V2", 1.5, DT, [plan], None)
    assert out.decision is not None and out.decision.approved_plan == plan.approved_plan
    assert "follows a revised plan (PLAN" in out.summary


def test_compare_finds_no_difference_for_the_same_decision() -> None:
    for record in sample_records("run-1", 3):
        assert compare(record, as_decision(record)) == []


def test_compare_lists_each_differing_field() -> None:
    record = decision_record(0, "PLAN", step=5, effective_step=12)
    other_plan = Plan(primitives=(PlanPrimitive(target_lane=3, speed_mps=9.0, hold_s=2.0),))
    replayed = as_decision(record, approved_plan=other_plan, effective_step=13)
    diffs = {d.field: (d.recorded, d.replayed) for d in compare(record, replayed)}
    assert set(diffs) == {"approved_plan", "effective_step"}
    assert diffs["effective_step"] == (12, 13)

    nack = as_decision(record, kind="NACK", verdict=record.verdict.model_copy(update={"ok": False}))
    assert [d.field for d in compare(record, nack)] == ["kind", "approved_plan", "verdict.ok"]
    assert set(COMPARED_FIELDS) >= {"kind", "approved_plan", "effective_step", "verdict.ok", "verdict.conflicts_with"}


def test_compare_ignores_the_order_of_conflicting_vehicles() -> None:
    record = decision_record(0, "NACK", step=5, effective_step=9)
    record = seal(
        record.model_copy(update={"verdict": record.verdict.model_copy(update={"conflicts_with": ("A", "B")})})
    )
    same = as_decision(record, verdict=record.verdict.model_copy(update={"conflicts_with": ("B", "A")}))
    other = as_decision(record, verdict=record.verdict.model_copy(update={"conflicts_with": ("A",)}))
    assert compare(record, same) == []
    assert [d.field for d in compare(record, other)] == ["verdict.conflicts_with"]


def test_explain_for_a_yielder_says_whose_request_it_yields_to() -> None:
    from mindcavs_proto import DirectiveCause

    plan = decision_record(0, "PLAN", step=10, effective_step=17, vehicle="V4")
    directive = seal(plan.model_copy(update={
        "request_id": "run-1:V2:9:yield:V4",
        "rationale": "asked to yield to V2 (request run-1:V2:9): slow by 1.0 m/s for 2.0 s in lane 1",
        "caused_by": DirectiveCause(request_id="run-1:V2:9", vehicle_id="V2"),
    }))
    out = explain("run-1", "V4", 2.0, DT, [directive], None)
    assert out.decision is not None and out.decision.caused_by is not None
    assert out.decision.caused_by.vehicle_id == "V2"
    assert "yield it was asked for" in out.summary and "so that V2 (request run-1:V2:9)" in out.summary
    assert "asked to yield to V2" in out.summary
