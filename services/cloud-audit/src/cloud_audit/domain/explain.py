"""Why was a vehicle told what it was told at time t: the decision in force, its reasons, its context (pure)."""

from __future__ import annotations

from collections.abc import Sequence

from mindcavs_proto import AuditRecord, TelemetryFrame

from ..models import DecisionBrief, Explanation, PlanInForce

TIME_EPS_S = 1e-9  # [s] steps * dt are compared with this slack, so 142 * 0.1 is "at" 14.2 s


def brief(record: AuditRecord, dt_s: float) -> DecisionBrief:
    """A record as a decision with its times in seconds."""
    return DecisionBrief(
        record_id=record.record_id,
        mec_id=record.mec_id,
        seq=record.seq,
        request_id=record.request_id,
        kind=record.kind,
        decided_step=record.step,
        decided_time_s=record.sim_time_s,
        effective_step=record.effective_step,
        effective_time_s=round(record.effective_step * dt_s, 9),
        rationale=record.rationale,
        reasoner=record.reasoner,
        verdict=record.verdict,
        intent=record.intent,
        plan=record.plan,
        approved_plan=record.approved_plan,
        caused_by=record.caused_by,
    )


def explain(
    run_id: str,
    vehicle_id: str,
    t_s: float,
    dt_s: float,
    records: Sequence[AuditRecord],
    frame: TelemetryFrame | None,
) -> Explanation:
    """Explain a vehicle's situation at `t_s` from its records (any order) and the telemetry frame at or before it.

    A decision is in force from its effective step (decided step + modelled latency) until the next decision
    for the vehicle takes effect; a NACK leaves the previously approved plan running (execute-after-approval).
    """
    ordered = sorted(records, key=lambda r: (r.effective_step, r.step, r.mec_id, r.seq))
    effective = [r for r in ordered if r.effective_step * dt_s <= t_s + TIME_EPS_S]
    in_force = effective[-1] if effective else None
    pending = [brief(r, dt_s) for r in ordered if r.sim_time_s <= t_s + TIME_EPS_S < r.effective_step * dt_s]
    approvals = [r for r in effective if r.approved_plan is not None]
    plan_in_force = None
    if approvals:
        approval = approvals[-1]
        assert approval.approved_plan is not None
        since_s = round(approval.effective_step * dt_s, 9)
        until_s = round(since_s + approval.approved_plan.duration_s, 9)
        plan_in_force = PlanInForce(
            record_id=approval.record_id,
            kind=approval.kind,
            plan=approval.approved_plan,
            since_s=since_s,
            until_s=until_s,
            running=t_s < until_s,
        )
    conflicting = []
    context = []
    if in_force is not None:
        context = list(in_force.context)
        wanted = set(in_force.verdict.conflicts_with)
        conflicting = [p for p in in_force.context if p.vehicle_id in wanted]
    vehicle = next((v for v in frame.vehicles if v.vehicle_id == vehicle_id), None) if frame else None
    return Explanation(
        run_id=run_id,
        vehicle_id=vehicle_id,
        t_s=t_s,
        dt_s=dt_s,
        summary=_summary(vehicle_id, t_s, dt_s, in_force, plan_in_force, len(pending)),
        decision=brief(in_force, dt_s) if in_force is not None else None,
        rationale=in_force.rationale if in_force is not None else None,
        conflicting_plans=conflicting,
        context_plans=context,
        plan_in_force=plan_in_force,
        pending=pending,
        vehicle=vehicle,
        telemetry=frame,
    )


def _summary(
    vehicle_id: str,
    t_s: float,
    dt_s: float,
    decision: AuditRecord | None,
    plan: PlanInForce | None,
    pending: int,
) -> str:
    waiting = f"; {pending} decision(s) taken but not yet in effect" if pending else ""
    if decision is None:
        return f"At {t_s:g} s no decision for {vehicle_id} had taken effect{waiting}."
    when = f"decided at {decision.sim_time_s:g} s, in effect from {decision.effective_step * dt_s:g} s"
    conflicts = decision.verdict.conflicts_with
    with_whom = f" (conflicts with {', '.join(conflicts)})" if conflicts else ""
    if decision.kind == "NACK":
        keeps = (
            f"keeps its plan approved by {plan.record_id}"
            if plan is not None and plan.running
            else "keeps its lane and speed"
        )
        return (
            f"At {t_s:g} s {vehicle_id} was refused (NACK, {when}){with_whom} and {keeps}: "
            f"{decision.rationale}{waiting}."
        )
    state = "running" if plan is not None and plan.running else "finished"
    cause = decision.caused_by
    if cause is not None:  # a directive: this vehicle did not ask; another's request needed it to make room
        return (
            f"At {t_s:g} s {vehicle_id} follows a yield it was asked for (directive {decision.request_id}, "
            f"{when}, {state}) so that {cause.vehicle_id} (request {cause.request_id}) gets a gap: "
            f"{decision.rationale}{waiting}."
        )
    what = "its plan as proposed" if decision.kind == "ACK" else "a revised plan"
    return (
        f"At {t_s:g} s {vehicle_id} follows {what} ({decision.kind}, {when}, {state}){with_whom}: "
        f"{decision.rationale}{waiting}."
    )
