"""Re-deciding a recorded request from its AuditRecord alone (`redecide`, pure) and the record's replay limits."""

from __future__ import annotations

from dataclasses import asdict
from types import MappingProxyType

from mindcavs_proto import (
    AuditRecord,
    Decision,
    IntentRequest,
    ReplayContext,
    RoadSpec,
    ValidatorVerdict,
    make_decision,
)

from .arbitration import ARBITER_REASONER
from .context import ArbiterLimits, ArbitrationContext
from .joint import JointPolicy, arbitrate_jointly, directive_of
from .latency import LatencyDraw, LatencyParams, effective_step
from .reasoner import Reasoner, RulesReasoner
from .revision import MAX_CANDIDATES

MAX_CANDIDATES_KEY = "max_candidates"  # the rules reasoner's search bound, carried in ReplayContext.limits


def limits_dict(limits: ArbiterLimits, max_candidates: int | None) -> dict[str, float | int]:
    """What `ReplayContext.limits` holds: every validator limit and the revision search bound."""
    out: dict[str, float | int] = {k: int(v) if isinstance(v, bool) else v for k, v in asdict(limits).items()}
    if max_candidates is not None:
        out[MAX_CANDIDATES_KEY] = max_candidates
    return out


def limits_from(values: dict[str, float | int]) -> ArbiterLimits:
    known = set(asdict(ArbiterLimits()))
    kept = {k: v for k, v in values.items() if k in known}
    # records decided before side-follow prediction existed carry no such key: re-decide them without it
    kept["side_follow"] = bool(kept.get("side_follow", False))
    # ... and records decided before the revision floor existed without that
    kept.setdefault("revision_floor_share", 0.0)
    return ArbiterLimits(**kept)  # type: ignore[arg-type]


def request_of(record: AuditRecord, replay: ReplayContext | None = None) -> IntentRequest:
    """The request an audit record was decided for (submission step/time from the replay context if known)."""
    obs = record.observation
    return IntentRequest(
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        step=replay.request_step if replay else obs.step,
        sim_time_s=replay.request_sim_time_s if replay else obs.sim_time_s,
        intent=record.intent,
        plan=record.plan,
        observation=obs,
    )


def default_reasoner(replay: ReplayContext | None) -> Reasoner:
    """The rules reasoner with the search bound the decision was made with."""
    bound = replay.limits.get(MAX_CANDIDATES_KEY) if replay is not None else None
    return RulesReasoner(max_candidates=int(bound) if bound is not None else MAX_CANDIDATES)


def redecide(record: AuditRecord, replay: ReplayContext | None = None, reasoner: Reasoner | None = None) -> Decision:
    """Re-decide the request of `record` from what the record carries; pure (no clock, no I/O, no randomness).

    `replay` defaults to `record.replay` (the arbiter fills it for every decision); with it the re-decision is
    exact: the same D (`record.context`), BSMs of the relevant vehicles, road, limits, latency draw, mode and
    reasoner. Without one only an approximation is possible: D from `record.context`, the requester's own
    observation as its state, no other vehicle's BSM, default limits, and the jitter implied by the recorded
    effective step. `reasoner` defaults to the rules reasoner with the recorded search bound (an LLM decision
    is replayed from its recorded output by the caller: see `mec_arbiter.replay`). A decision the node made
    itself (`reasoner == "arbiter"`: late or unlisted request, run over) is reproduced as that NACK.
    """
    replay = replay if replay is not None else record.replay
    request = request_of(record, replay)
    cause = record.caused_by
    if cause is not None:  # a yielder's record: re-decide the request that caused it, then take its directive
        request = request.model_copy(update={"request_id": cause.request_id, "vehicle_id": cause.vehicle_id})
    if replay is not None:
        limits = limits_from(replay.limits)
        params = LatencyParams(**replay.latency)
        draw = LatencyDraw(params, replay.jitter_s)
        dt_s, road, bsms = replay.dt_s, replay.road, {b.vehicle_id: b for b in replay.bsms}
        allow_revision = replay.mode != "fcfs"
        decided_step = replay.decided_step
        if replay.reasoner == ARBITER_REASONER:
            return _node_nack(record, decided_step, params, dt_s, request.step)
    else:
        limits = ArbiterLimits()
        params = LatencyParams()
        dt_s = 0.1
        decided_step = record.step
        nominal = params.nominal_s(record.kind)
        draw = LatencyDraw(params, (record.effective_step - decided_step) * dt_s - nominal)
        lanes = max([record.observation.lane, *(p.target_lane for p in record.plan.primitives)])
        road = RoadSpec(lanes_count=min(8, max(lanes, 1)))
        bsms = {}
        allow_revision = True
    ack_eff = effective_step(decided_step, draw.latency_s("ACK"), dt_s, request.step)
    plan_eff = effective_step(decided_step, draw.latency_s("PLAN"), dt_s, request.step)
    context = ArbitrationContext(
        run_id=record.run_id,
        road=road,
        dt_s=dt_s,
        decided_step=decided_step,
        effective_step=ack_eff,
        bsms=MappingProxyType(bsms),
        active_plans=record.context,
        revision_effective_step=plan_eff,
        allow_revision=allow_revision,
    )
    policy = JointPolicy.from_dict(replay.joint) if replay is not None and replay.joint is not None else None
    not_yielding = frozenset(replay.not_yielding) if replay is not None else frozenset()
    arbitration, joint = arbitrate_jointly(
        request, context, limits, reasoner or default_reasoner(replay), policy, not_yielding
    )
    kind = arbitration.kind
    plan_effective = effective_step(decided_step, draw.latency_s("PLAN"), dt_s, request.step)
    if cause is not None:
        if joint is None or joint.yielder_id != record.vehicle_id:
            return make_decision(
                kind="NACK", request_id=record.request_id, run_id=record.run_id, vehicle_id=record.vehicle_id,
                mec_id=record.mec_id, decided_step=decided_step, effective_step=plan_effective,
                modelled_latency_s=draw.latency_s("PLAN"), rationale="re-deciding the cause issued no such directive",
                reasoner=arbitration.reasoner or record.reasoner, verdict=ValidatorVerdict(ok=False),
            )
        directive = directive_of(request, joint, decided_step, plan_effective)
        return make_decision(
            kind="PLAN", approved_plan=directive.approved_plan, request_id=record.request_id, run_id=record.run_id,
            vehicle_id=record.vehicle_id, mec_id=record.mec_id, decided_step=decided_step,
            effective_step=directive.effective_step, modelled_latency_s=draw.latency_s("PLAN"),
            rationale=directive.rationale, reasoner=arbitration.reasoner or record.reasoner,
            verdict=ValidatorVerdict(ok=True),
        )
    directive_ids = (directive_of(request, joint, decided_step, plan_effective).directive_id,) if joint else ()
    return make_decision(
        kind=kind,
        approved_plan=arbitration.plan,
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        mec_id=record.mec_id,
        decided_step=decided_step,
        effective_step=effective_step(decided_step, draw.latency_s(kind), dt_s, request.step),
        modelled_latency_s=draw.latency_s(kind),
        rationale=arbitration.rationale,
        reasoner=arbitration.reasoner or record.reasoner,
        verdict=arbitration.verdict,
        directive_ids=directive_ids,
    )


def _node_nack(record: AuditRecord, decided_step: int, params: LatencyParams, dt_s: float, step: int) -> Decision:
    # The node NACKs such requests at the nominal NACK latency without a draw; the reason is the record's own.
    latency_s = params.nack_s
    reasons = record.verdict.reasons or (record.rationale,)
    return make_decision(
        kind="NACK",
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        mec_id=record.mec_id,
        decided_step=decided_step,
        effective_step=effective_step(decided_step, latency_s, dt_s, step),
        modelled_latency_s=latency_s,
        rationale=f"rejected: {reasons[0]}",
        reasoner=ARBITER_REASONER,
        verdict=ValidatorVerdict(ok=False, reasons=(reasons[0],)),
    )
