"""The arbitration service layer: priority-ordered batches, reasoner + safety validator, D, decisions, audit chain."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import replace
from types import MappingProxyType

from mindcavs_proto import (
    BSM,
    GENESIS_HASH,
    AckDecision,
    ActivePlan,
    ArbiterStatus,
    AuditRecord,
    Decision,
    DecisionKind,
    IntentRequest,
    NackDecision,
    Plan,
    PlanDecision,
    RunInfo,
    Tick,
    ValidatorVerdict,
    seal,
)

from .context import ArbiterLimits, ArbitrationContext, start_state
from .database import ActivePlanDB
from .latency import LatencyDraw, LatencyModel, LatencyParams, effective_step
from .priority import in_priority_order
from .reasoner import Reasoner
from .validator import active_plan_occupancy, validate

log = logging.getLogger(__name__)

VALIDATOR_SUFFIX = "; rejected by safety validator"
KINDS: tuple[DecisionKind, ...] = ("ACK", "PLAN", "NACK")


class NoRunError(RuntimeError):
    """A batch was given before any run started."""


class Arbiter:
    """One MEC's arbitration state: the current run, D, the latest BSMs, counters and the audit chain.

    Not thread-safe: the node drives it from a single worker thread. The audit sequence number and
    hash chain run for the lifetime of the object (the process), across runs.
    """

    def __init__(
        self,
        mec_id: str,
        reasoner: Reasoner,
        limits: ArbiterLimits,
        config_version: str,
        latency: LatencyParams | None = None,
        *,
        d_safe_from_scenario: bool = False,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.mec_id = mec_id
        self.reasoner = reasoner
        self.config_version = config_version
        self.latency_params = latency or LatencyParams()
        self._base_limits = limits
        self._d_safe_from_scenario = d_safe_from_scenario
        self._wall_clock = wall_clock
        self.limits = limits
        self.run: RunInfo | None = None
        self.dt_s = 0.1
        self.db = ActivePlanDB(self.dt_s)
        self._bsms: dict[str, BSM] = {}
        self._latency = LatencyModel.from_params(0, self.latency_params)
        self._counts: dict[str, Counter[str]] = {}
        self.next_seq = 0
        self.last_hash = GENESIS_HASH

    @property
    def run_id(self) -> str | None:
        return self.run.run_id if self.run else None

    def start_run(self, run_info: RunInfo) -> None:
        """Reset the per-run state (D, BSMs, latency generator, counters) for a new run."""
        self.run = run_info
        self.dt_s = run_info.scenario.dt_s
        self.limits = (
            replace(self._base_limits, d_safe_m=run_info.scenario.d_safe_m)
            if self._d_safe_from_scenario
            else self._base_limits
        )
        self.db = ActivePlanDB(self.dt_s)
        self._bsms = {}
        self._latency = LatencyModel.from_params(run_info.seed, self.latency_params)
        self._counts[run_info.run_id] = Counter()
        log.info("run %s started (scenario %s, seed %d)", run_info.run_id, run_info.scenario.name, run_info.seed)

    def on_tick(self, tick: Tick) -> bool:
        """Take the tick's BSMs as the latest world state and expire finished plans; False if not this run's."""
        if self.run is None or tick.run_id != self.run.run_id:
            return False
        self._bsms = {b.vehicle_id: b for b in tick.bsms}
        # The tick carries every vehicle of the region: one that is missing has left it.
        for vehicle_id in [p.vehicle_id for p in self.db.snapshot() if p.vehicle_id not in self._bsms]:
            self.db.drop_vehicle(vehicle_id)
        self.db.expire(tick.step)
        return True

    def decide_batch(self, requests: Iterable[IntentRequest], decided_step: int) -> list[tuple[Decision, AuditRecord]]:
        """Decide the requests of one step in priority order; earlier approvals are in D for later requests."""
        if self.run is None:
            raise NoRunError("no run has started: a tick with `run` must come first")
        return [self._decide(request, decided_step) for request in in_priority_order(requests)]

    def reject(self, request: IntentRequest, reason: str, decided_step: int) -> tuple[Decision, AuditRecord]:
        """NACK a request outside the normal batch path (never listed by a tick, run ended), with its record.

        Uses the nominal NACK latency without a draw, so such timing accidents do not shift the seeded
        latency stream of the regular decisions.
        """
        started = time.perf_counter()
        context_plans = self.db.snapshot() if request.run_id == self.run_id else ()
        latency_s = self.latency_params.nack_s
        eff = effective_step(decided_step, latency_s, self.dt_s, request.step)
        verdict = ValidatorVerdict(ok=False, reasons=(reason,))
        if request.run_id == self.run_id:
            self.db.record_rejection(request, reason)
        return self._finish(
            request,
            decided_step,
            kind="NACK",
            approved=None,
            rationale=f"rejected: {reason}",
            verdict=verdict,
            latency_s=latency_s,
            eff=eff,
            context_plans=context_plans,
            reasoner_name="arbiter",
            started=started,
        )

    def status(self, run_id: str | None = None) -> ArbiterStatus:
        """Decision counts of `run_id` (default: the current run) and the size of D if it is the current run."""
        rid = run_id or self.run_id
        counts = self._counts.get(rid or "", Counter())
        return ArbiterStatus(
            mec_id=self.mec_id,
            run_id=rid,
            decisions={kind: counts[kind] for kind in KINDS},
            active_plans=len(self.db) if rid is not None and rid == self.run_id else 0,
        )

    def context(self, decided_step: int, effective_step_: int) -> ArbitrationContext:
        """The context a decision at `decided_step` taking effect at `effective_step_` is taken against."""
        assert self.run is not None
        return ArbitrationContext(
            run_id=self.run.run_id,
            road=self.run.scenario.road,
            dt_s=self.dt_s,
            decided_step=decided_step,
            effective_step=effective_step_,
            bsms=MappingProxyType(dict(self._bsms)),
            active_plans=self.db.snapshot(),
        )

    def _decide(self, request: IntentRequest, decided_step: int) -> tuple[Decision, AuditRecord]:
        started = time.perf_counter()
        before = self.db.snapshot()
        draw = self._latency.draw()  # exactly one draw per decision, whatever its outcome
        context = self.context(decided_step, self._effective(draw, "ACK", decided_step, request))
        proposal = self.reasoner.propose(request, context, self.limits)
        kind, plan, rationale, verdict = proposal.kind, proposal.plan, proposal.rationale, proposal.verdict
        if kind == "ACK":
            plan = request.plan  # ACK approves the plan as proposed, whatever else the reasoner returned
        if kind == "PLAN" and plan is None:
            kind, rationale = "NACK", f"{rationale}; reasoner proposed PLAN without a plan"

        approved: Plan | None = None
        if kind in ("ACK", "PLAN"):
            assert plan is not None
            # Algorithm 1: the deterministic validator always has the last word on an approval.
            context = context.at_effective_step(self._effective(draw, kind, decided_step, request))
            verdict = validate(request, context, self.limits, plan=plan)
            if verdict.ok:
                approved = plan
            else:
                kind, rationale = "NACK", rationale + VALIDATOR_SUFFIX
        if verdict is None:
            verdict = ValidatorVerdict(ok=False, reasons=(rationale,))

        latency_s = draw.latency_s(kind)
        eff = self._effective(draw, kind, decided_step, request)
        if approved is not None:
            self._commit(request, approved, context)
        else:
            self.db.record_rejection(request, rationale)
        return self._finish(
            request,
            decided_step,
            kind=kind,
            approved=approved,
            rationale=rationale,
            verdict=verdict,
            latency_s=latency_s,
            eff=eff,
            context_plans=before,
            reasoner_name=self.reasoner.name,
            started=started,
        )

    def _effective(self, draw: LatencyDraw, kind: DecisionKind, decided_step: int, request: IntentRequest) -> int:
        return effective_step(decided_step, draw.latency_s(kind), self.dt_s, request.step)

    def _commit(self, request: IntentRequest, plan: Plan, context: ArbitrationContext) -> None:
        start = start_state(request, context)
        active = ActivePlan(
            vehicle_id=request.vehicle_id,
            request_id=request.request_id,
            plan=plan,
            start_step=start.step,
            start_sim_time_s=start.sim_time_s,
            start_x_m=start.x_m,
            start_lane=start.lane,
            start_speed_mps=start.speed_mps,
        )
        # The occupancy's end covers a lane change that runs past the last primitive.
        self.db.add(active, end_step=active_plan_occupancy(active, self.dt_s, self.limits).end_step)

    def _finish(
        self,
        request: IntentRequest,
        decided_step: int,
        kind: DecisionKind,
        approved: Plan | None,
        rationale: str,
        verdict: ValidatorVerdict,
        latency_s: float,
        eff: int,
        context_plans: tuple[ActivePlan, ...],
        reasoner_name: str,
        started: float,
    ) -> tuple[Decision, AuditRecord]:
        common = dict(
            request_id=request.request_id,
            run_id=request.run_id,
            vehicle_id=request.vehicle_id,
            mec_id=self.mec_id,
            decided_step=decided_step,
            effective_step=eff,
            modelled_latency_s=latency_s,
            rationale=rationale,
            reasoner=reasoner_name,
            verdict=verdict,
        )
        decision: Decision
        if kind == "ACK":
            decision = AckDecision(approved_plan=approved, **common)
        elif kind == "PLAN":
            decision = PlanDecision(approved_plan=approved, **common)
        else:
            decision = NackDecision(**common)
        latency_ms = (time.perf_counter() - started) * 1000.0
        self._counts.setdefault(request.run_id, Counter())[kind] += 1

        seq = self.next_seq
        record = seal(
            AuditRecord(
                record_id=f"{self.mec_id}:{seq}",
                mec_id=self.mec_id,
                seq=seq,
                run_id=request.run_id,
                request_id=request.request_id,
                vehicle_id=request.vehicle_id,
                kind=kind,
                step=decided_step,
                sim_time_s=round(decided_step * self.dt_s, 9),
                effective_step=eff,
                wall_time_unix_s=self._wall_clock(),
                arbitration_latency_ms=latency_ms,
                reasoner=reasoner_name,
                config_version=self.config_version,
                intent=request.intent,
                plan=request.plan,
                approved_plan=approved,
                observation=request.observation,
                rationale=rationale,
                verdict=verdict,
                context=context_plans,
                prev_hash=self.last_hash,
            )
        )
        self.next_seq = seq + 1
        self.last_hash = record.hash
        return decision, record
