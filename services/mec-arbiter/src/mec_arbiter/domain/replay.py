"""What re-deciding a recorded request needs beyond its AuditRecord, and the pure `redecide` entry point."""

from __future__ import annotations

from dataclasses import asdict
from types import MappingProxyType

from mindcavs_proto import (
    BSM,
    AckDecision,
    AuditRecord,
    Decision,
    IntentRequest,
    Mode,
    NackDecision,
    PlanDecision,
    RoadSpec,
)
from pydantic import BaseModel, ConfigDict

from .context import ArbiterLimits, ArbitrationContext
from .latency import LatencyDraw, LatencyParams, effective_step
from .reasoner import Proposal, Reasoner, RulesReasoner


class ReplayContext(BaseModel):
    """Inputs of one decision that an AuditRecord (proto) does not carry yet; kept beside the audit stream.

    With these and the record (its `context` = D before the decision, its observation, intent and plan)
    `redecide` reproduces the decision exactly. See docs/arbitration.md, "Replay".
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    record_id: str
    record_hash: str = ""
    request_step: int
    request_sim_time_s: float
    decided_step: int
    bsms: tuple[BSM, ...]
    road: RoadSpec
    dt_s: float
    mode: Mode
    seed: int
    limits: dict[str, float | int]
    latency: dict[str, float]
    jitter_s: float
    reasoner: str
    raw_output: str | None = None  # an LLM's verbatim answer: replayed instead of asking the LLM again
    batch_index: int = 0
    batch_size: int = 1


class RecordedReasoner:
    """Replays what a reasoner answered (an LLM's verbatim output), parsing it the way the LLM client does."""

    def __init__(self, name: str, raw_output: str, parse) -> None:
        self.name = name
        self._raw = raw_output
        self._parse = parse

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        return self._parse(self._raw, request, context, limits)


def limits_from(values: dict[str, float | int]) -> ArbiterLimits:
    known = set(asdict(ArbiterLimits()))
    return ArbiterLimits(**{k: v for k, v in values.items() if k in known})


def request_of(record: AuditRecord, replay: ReplayContext | None) -> IntentRequest:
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


def redecide(record: AuditRecord, replay: ReplayContext | None = None, reasoner: Reasoner | None = None) -> Decision:
    """Re-decide the request of `record` from its recorded context; pure (no clock, no I/O, no randomness).

    Without `replay` the record alone is used: D from `record.context`, the requester's own observation
    as its state, no other vehicle's BSM, default limits, and the jitter implied by the recorded
    effective step; such a re-decision is approximate. `reasoner` defaults to the rules reasoner (an LLM
    decision replays its recorded output when `replay.raw_output` is set; see `mec_arbiter.replay`).
    """
    from .arbiter import arbitrate  # the arbiter module imports this one for ReplayContext

    request = request_of(record, replay)
    if replay is not None:
        limits = limits_from(replay.limits)
        params = LatencyParams(**replay.latency)
        draw = LatencyDraw(params, replay.jitter_s)
        dt_s, road, bsms = replay.dt_s, replay.road, {b.vehicle_id: b for b in replay.bsms}
        allow_revision = replay.mode != "fcfs"
        decided_step = replay.decided_step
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
    outcome = arbitrate(request, context, limits, reasoner or RulesReasoner())
    kind = outcome.kind
    common = dict(
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        mec_id=record.mec_id,
        decided_step=decided_step,
        effective_step=effective_step(decided_step, draw.latency_s(kind), dt_s, request.step),
        modelled_latency_s=draw.latency_s(kind),
        rationale=outcome.rationale,
        reasoner=outcome.reasoner or record.reasoner,
        verdict=outcome.verdict,
    )
    if kind == "ACK":
        return AckDecision(approved_plan=outcome.plan, **common)
    if kind == "PLAN":
        return PlanDecision(approved_plan=outcome.plan, **common)
    return NackDecision(**common)
