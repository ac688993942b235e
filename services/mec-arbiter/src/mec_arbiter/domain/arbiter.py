"""The arbitration service layer: ordered batches, reasoner + safety validator, D, decisions, audit chain, state."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from types import MappingProxyType
from typing import Any

import numpy as np
from mindcavs_proto import (
    BSM,
    GENESIS_HASH,
    AckDecision,
    ActivePlan,
    ArbiterStatus,
    AuditRecord,
    CanonicalFragments,
    Decision,
    DecisionKind,
    IntentRequest,
    NackDecision,
    Plan,
    PlanDecision,
    ReplayContext,
    RunInfo,
    Tick,
    ValidatorVerdict,
    seal_encoded,
)

from .context import ArbiterLimits, ArbitrationContext, start_state
from .database import ActivePlanDB, Rejection
from .latency import LatencyDraw, LatencyModel, LatencyParams, effective_step
from .occupancy import Occupancy
from .priority import in_priority_order
from .reasoner import Reasoner
from .replay import ARBITER_REASONER, limits_dict
from .validator import BSM_TABLE_KEY, BsmTable, active_plan_occupancy, relevant_vehicles, validate

log = logging.getLogger(__name__)

VALIDATOR_SUFFIX = "; rejected by safety validator"
KINDS: tuple[DecisionKind, ...] = ("ACK", "PLAN", "NACK")
FCFS_SALT = 0xFCF5  # mixed into the FCFS arrival-order seed so it is independent of the latency stream


class NoRunError(RuntimeError):
    """A batch was given before any run started."""


@dataclass(frozen=True)
class Arbitration:
    """What Algorithm 1 made of one request: the kind, the approved plan, rationale, verdict, who decided."""

    kind: DecisionKind
    plan: Plan | None
    rationale: str
    verdict: ValidatorVerdict
    reasoner: str | None = None
    raw_output: str | None = None


def arbitrate(
    request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits, reasoner: Reasoner
) -> Arbitration:
    """Algorithm 1 for one request: the reasoner proposes, the deterministic validator has the last word.

    `context` is at the ACK effective step, with `revision_effective_step` set for a PLAN. Pure given a
    deterministic reasoner (the arbiter and `redecide` both call this).
    """
    proposal = reasoner.propose(request, context, limits)
    kind, plan, rationale, verdict = proposal.kind, proposal.plan, proposal.rationale, proposal.verdict
    if kind == "ACK":
        plan = request.plan  # ACK approves the plan as proposed, whatever else the reasoner returned
    if kind == "PLAN" and plan is None:
        kind, rationale = "NACK", f"{rationale}; reasoner proposed PLAN without a plan"
    if kind == "PLAN" and not context.allow_revision:
        kind, plan, rationale = "NACK", None, f"{rationale}; revisions are not allowed in FCFS mode"
    approved: Plan | None = None
    if kind in ("ACK", "PLAN"):
        assert plan is not None
        final_context = context if kind == "ACK" else context.for_revision()
        if getattr(reasoner, "validates_itself", False) and proposal.final_verdict is not None:
            verdict = proposal.final_verdict  # the same validator already ran on this plan and context
        else:
            verdict = validate(request, final_context, limits, plan=plan, revised=kind == "PLAN")
        if verdict.ok:
            approved = plan
        else:
            kind = "NACK"
            rationale = f"{rationale}{VALIDATOR_SUFFIX}: {'; '.join(verdict.reasons)}"
    if verdict is None:
        verdict = ValidatorVerdict(ok=False, reasons=(rationale,))
    return Arbitration(kind, approved, rationale, verdict, proposal.reasoner, proposal.raw_output)


@dataclass
class Outcome:
    """One decision before its audit record is sealed (the node replies first, seals after the batch)."""

    request: IntentRequest
    decision: Decision
    kind: DecisionKind
    approved: Plan | None
    rationale: str
    verdict: ValidatorVerdict
    decided_step: int
    eff: int
    context_plans: tuple[ActivePlan, ...]
    reasoner_name: str
    arbitration_ms: float
    wall_time_unix_s: float
    change: dict[str, Any]  # what changed in D, for the durable journal
    replay: ReplayContext | None = None


class Arbiter:
    """One MEC's arbitration state: the current run, D, the latest BSMs, counters and the audit chain.

    Not thread-safe: the node drives it from a single worker thread. The audit sequence number and
    hash chain run for the lifetime of the MEC (across runs and, with the node's journal, restarts).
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
        keep_replay: bool = True,
    ) -> None:
        self.mec_id = mec_id
        self.reasoner = reasoner
        self.config_version = config_version
        self.latency_params = latency or LatencyParams()
        self._base_limits = limits
        self._d_safe_from_scenario = d_safe_from_scenario
        self._wall_clock = wall_clock
        self.keep_replay = keep_replay
        self.limits = limits
        self.run: RunInfo | None = None
        self.dt_s = 0.1
        self.db = ActivePlanDB(self.dt_s)
        self._bsms: dict[str, BSM] = {}
        # other vehicles' predictions, reused by the decisions of one tick (see `predict_others`)
        self._predictions: dict[str, tuple] = {}
        self._limits_cache: tuple[tuple, dict[str, float | int]] | None = None
        self._latency = LatencyModel.from_params(0, self.latency_params)
        self._counts: dict[str, Counter[str]] = {}
        self.next_seq = 0
        self.last_hash = GENESIS_HASH
        self.last_step = 0
        # canonical JSON of the plans and BSMs that consecutive audit records share (same bytes, made once)
        self._fragments = CanonicalFragments()
        self._table: tuple[dict[str, BSM], BsmTable] | None = None  # (the BSMs it was made of, the table)

    @property
    def run_id(self) -> str | None:
        return self.run.run_id if self.run else None

    @property
    def mode(self) -> str:
        return self.run.mode if self.run else "mind"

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
        self._predictions = {}
        self._latency = LatencyModel.from_params(run_info.seed, self.latency_params)
        self._counts[run_info.run_id] = Counter()
        self.last_step = 0
        log.info(
            "run %s started (scenario %s, mode %s, seed %d)",
            run_info.run_id,
            run_info.scenario.name,
            run_info.mode,
            run_info.seed,
        )

    def on_tick(self, tick: Tick) -> bool:
        """Take the tick's BSMs as the latest world state and expire finished plans; False if not this run's."""
        if self.run is None or tick.run_id != self.run.run_id:
            return False
        self._bsms = {b.vehicle_id: b for b in tick.bsms}
        self._predictions = {}  # every BSM is new: no prediction of the last tick is reused
        self.last_step = tick.step
        # The tick carries every vehicle of the region: one that is missing has left it.
        for vehicle_id in [p.vehicle_id for p in self.db.snapshot() if p.vehicle_id not in self._bsms]:
            self.db.drop_vehicle(vehicle_id)
        self.db.expire(tick.step)
        return True

    def drop_vehicle(self, vehicle_id: str) -> bool:
        """Forget a vehicle's active plan (its agent's liveliness token went away); True if it had one."""
        return self.db.drop_vehicle(vehicle_id) is not None

    # --- deciding --------------------------------------------------------------------------------

    def order(self, requests: Iterable[IntentRequest], decided_step: int) -> list[IntentRequest]:
        """Decision order of one step's batch: priority order, or the modelled arrival order in FCFS mode.

        FCFS arrival is a permutation of the batch (canonically sorted by request id first) drawn from
        numpy's default_rng((run seed, decided step, FCFS_SALT)): deterministic per run and step, and
        independent of how many decisions came before or of real network timing.
        """
        if self.run is not None and self.run.mode == "fcfs":
            canonical = sorted(requests, key=lambda r: r.request_id)
            rng = np.random.default_rng((self.run.seed, decided_step, FCFS_SALT))
            return [canonical[i] for i in rng.permutation(len(canonical))]
        return in_priority_order(requests)

    def decide_batch(self, requests: Iterable[IntentRequest], decided_step: int) -> list[tuple[Decision, AuditRecord]]:
        """Decide the requests of one step in order; earlier approvals are in D for later requests."""
        return [(o.decision, self.seal(o)) for o in self.decide_iter(requests, decided_step)]

    def decide_iter(self, requests: Iterable[IntentRequest], decided_step: int) -> Iterator[Outcome]:
        """Like `decide_batch`, one outcome at a time, without sealing (call `seal` on each, in order)."""
        if self.run is None:
            raise NoRunError("no run has started: a tick with `run` must come first")
        ordered = self.order(requests, decided_step)
        for index, request in enumerate(ordered):
            yield self._decide(request, decided_step, index, len(ordered))

    def reject(self, request: IntentRequest, reason: str, decided_step: int) -> tuple[Decision, AuditRecord]:
        """NACK a request outside the normal batch path, with its record (see `reject_outcome`)."""
        outcome = self.reject_outcome(request, reason, decided_step)
        return outcome.decision, self.seal(outcome)

    def reject_outcome(self, request: IntentRequest, reason: str, decided_step: int) -> Outcome:
        """NACK a request outside the normal batch path (never listed by a tick, run ended).

        Uses the nominal NACK latency without a draw, so such timing accidents do not shift the seeded
        latency stream of the regular decisions.
        """
        started = time.perf_counter()
        current = request.run_id == self.run_id
        context_plans = self.db.snapshot() if current else ()
        latency_s = self.latency_params.nack_s
        eff = effective_step(decided_step, latency_s, self.dt_s, request.step)
        verdict = ValidatorVerdict(ok=False, reasons=(reason,))
        rationale = f"rejected: {reason}"
        change: dict[str, Any] = {"op": "decision", "kind": "NACK", "run_id": request.run_id, "draws": None}
        if current:
            self._reject_in_db(request, rationale, change)
        replay = self._replay_context(request, decided_step, (), 0.0, ARBITER_REASONER, None, 0, 1)
        return self._outcome(
            request,
            decided_step,
            "NACK",
            None,
            rationale,
            verdict,
            latency_s,
            eff,
            context_plans,
            ARBITER_REASONER,
            started,
            change,
            replay,
        )

    def _decide(self, request: IntentRequest, decided_step: int, index: int, size: int) -> Outcome:
        started = time.perf_counter()
        assert self.run is not None
        draw = self._latency.draw()  # exactly one draw per decision, whatever its outcome
        context = self._context_of_relevant(
            request,
            decided_step,
            self._effective(draw, "ACK", decided_step, request),
            self._effective(draw, "PLAN", decided_step, request),
        )
        before = context.active_plans
        result = arbitrate(request, context, self.limits, self.reasoner)
        kind = result.kind
        latency_s = draw.latency_s(kind)
        eff = self._effective(draw, kind, decided_step, request)
        change: dict[str, Any] = {
            "op": "decision",
            "kind": kind,
            "run_id": request.run_id,
            "draws": self._latency.draws,
        }
        if result.plan is not None:
            final_context = context if kind == "ACK" else context.for_revision()
            self._commit(request, result.plan, final_context, change)
        else:
            self._reject_in_db(request, result.rationale, change)
        replay = self._replay_context(
            request,
            decided_step,
            tuple(context.bsms[v] for v in sorted(context.bsms)),
            draw.jitter_s,
            result.reasoner or self.reasoner.name,
            result.raw_output,
            index,
            size,
        )
        return self._outcome(
            request,
            decided_step,
            kind,
            result.plan,
            result.rationale,
            result.verdict,
            latency_s,
            eff,
            before,
            result.reasoner or self.reasoner.name,
            started,
            change,
            replay,
        )

    def _context_of_relevant(
        self, request: IntentRequest, decided_step: int, effective_step_: int, revision_effective_step: int
    ) -> ArbitrationContext:
        """`context(...)` narrowed to the vehicles `relevant_vehicles` finds for `request`.

        Decide (and record) against the vehicles that can matter to this request only: the others
        cannot change the outcome, and leaving them out keeps a decision and its audit record
        O(nearby vehicles) rather than O(region). `redecide` gets the same context from the record.
        The region-wide pass works on the tick's BSM table and on D's own mapping (no per-decision copy
        of either); the narrowed context keeps their orders: BSMs as the tick lists them, plans by id.
        """
        plans = self.db.plans_by_vehicle()
        region = self._context_with(
            decided_step, effective_step_, revision_effective_step, MappingProxyType(self._bsms), (), {}
        )
        table = self._bsm_table()
        relevant = relevant_vehicles(
            request, region, self.limits, table=table, plans=plans, plan_end_steps=self.db.end_steps_by_vehicle()
        )
        rows = sorted(k for v in relevant if (k := table.index.get(v)) is not None)
        occupancies = self.db.occupancies_by_vehicle()
        return replace(
            region,
            bsms=MappingProxyType({table.ids[k]: table.objs[k] for k in rows}),
            active_plans=tuple(plans[v] for v in sorted(relevant) if v in plans),
            plan_occupancies=MappingProxyType({v: occupancies[v] for v in relevant if v in occupancies}),
        )

    def _bsm_table(self) -> BsmTable:
        """The current tick's BSMs as arrays, made on first use and shared with the predictions of the tick."""
        if self._table is None or self._table[0] is not self._bsms:
            self._table = (self._bsms, BsmTable.of(self._bsms))
            self._predictions[BSM_TABLE_KEY] = self._table[1]
        return self._table[1]

    def _replay_context(
        self,
        request: IntentRequest,
        decided_step: int,
        bsms: tuple[BSM, ...],
        jitter_s: float,
        reasoner: str,
        raw_output: str | None,
        index: int,
        size: int,
    ) -> ReplayContext | None:
        """What re-deciding this decision needs beyond I, P, o and D (carried by its AuditRecord)."""
        if not self.keep_replay or self.run is None:
            return None
        return ReplayContext(
            request_step=request.step,
            request_sim_time_s=request.sim_time_s,
            decided_step=decided_step,
            bsms=bsms,
            road=self.run.scenario.road,
            dt_s=self.dt_s,
            mode=self.run.mode,
            seed=self.run.seed,
            limits=self._replay_limits(),
            latency=asdict(self.latency_params),
            jitter_s=jitter_s,
            reasoner=reasoner,
            raw_output=raw_output,
            batch_index=index,
            batch_size=size,
        )

    def _replay_limits(self) -> dict[str, float | int]:
        # the same for every decision of a run: made once (dataclasses.asdict is slow), copied by ReplayContext
        key = (self.limits, self._max_candidates)
        if self._limits_cache is None or self._limits_cache[0] != key:
            self._limits_cache = (key, limits_dict(self.limits, self._max_candidates))
        return self._limits_cache[1]

    @property
    def _max_candidates(self) -> int | None:
        # the rules reasoner's search bound (an llm reasoner's rules fallback has one too)
        for reasoner in (self.reasoner, getattr(self.reasoner, "fallback", None)):
            bound = getattr(reasoner, "max_candidates", None)
            if bound is not None:
                return int(bound)
        return None

    def _effective(self, draw: LatencyDraw, kind: DecisionKind, decided_step: int, request: IntentRequest) -> int:
        return effective_step(decided_step, draw.latency_s(kind), self.dt_s, request.step)

    def _commit(self, request: IntentRequest, plan: Plan, context: ArbitrationContext, change: dict) -> None:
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
        occupancy = active_plan_occupancy(active, self.dt_s, self.limits, self._lane_width)
        self.db.add(active, end_step=occupancy.end_step, occupancy=occupancy)
        change.update(vehicle_id=request.vehicle_id, active=active.model_dump(mode="json"), end_step=occupancy.end_step)

    def _reject_in_db(self, request: IntentRequest, rationale: str, change: dict) -> None:
        rejection = self.db.record_rejection(request, rationale)
        change.update(vehicle_id=request.vehicle_id, rejection=asdict(rejection))

    @property
    def _lane_width(self) -> float:
        return self.run.scenario.road.lane_width_m if self.run else 4.0

    def _outcome(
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
        change: dict[str, Any],
        replay: ReplayContext | None,
    ) -> Outcome:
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
        self._counts.setdefault(request.run_id, Counter())[kind] += 1
        return Outcome(
            request=request,
            decision=decision,
            kind=kind,
            approved=approved,
            rationale=rationale,
            verdict=verdict,
            decided_step=decided_step,
            eff=eff,
            context_plans=context_plans,
            reasoner_name=reasoner_name,
            arbitration_ms=(time.perf_counter() - started) * 1000.0,
            wall_time_unix_s=self._wall_clock(),
            change=change,
            replay=replay,
        )

    def seal(self, outcome: Outcome) -> AuditRecord:
        """The outcome's audit record, next in the hash chain (call in decision order)."""
        return self.seal_encoded(outcome)[0]

    def seal_encoded(self, outcome: Outcome) -> tuple[AuditRecord, bytes]:
        """`seal`, with the record's stored form (sorted-key JSON, hash included) made from the same pieces."""
        request = outcome.request
        seq = self.next_seq
        record, body = seal_encoded(
            AuditRecord(
                record_id=f"{self.mec_id}:{seq}",
                mec_id=self.mec_id,
                seq=seq,
                run_id=request.run_id,
                request_id=request.request_id,
                vehicle_id=request.vehicle_id,
                kind=outcome.kind,
                step=outcome.decided_step,
                sim_time_s=round(outcome.decided_step * self.dt_s, 9),
                effective_step=outcome.eff,
                wall_time_unix_s=outcome.wall_time_unix_s,
                arbitration_latency_ms=outcome.arbitration_ms,
                reasoner=outcome.reasoner_name,
                config_version=self.config_version,
                intent=request.intent,
                plan=request.plan,
                approved_plan=outcome.approved,
                observation=request.observation,
                rationale=outcome.rationale,
                verdict=outcome.verdict,
                context=outcome.context_plans,
                replay=outcome.replay,
                prev_hash=self.last_hash,
            ),
            self._fragments,
        )
        self.next_seq = seq + 1
        self.last_hash = record.hash
        return record, body

    # --- read-outs -------------------------------------------------------------------------------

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

    def context(
        self, decided_step: int, effective_step_: int, revision_effective_step: int | None = None
    ) -> ArbitrationContext:
        """The context a decision at `decided_step` taking effect at `effective_step_` is taken against."""
        return self._context_with(
            decided_step,
            effective_step_,
            revision_effective_step,
            MappingProxyType(dict(self._bsms)),
            self.db.snapshot(),
            self.db.occupancies(),
        )

    def _context_with(
        self,
        decided_step: int,
        effective_step_: int,
        revision_effective_step: int | None,
        bsms: Mapping[str, BSM],
        active_plans: tuple[ActivePlan, ...],
        plan_occupancies: dict[str, Occupancy],
    ) -> ArbitrationContext:
        assert self.run is not None
        return ArbitrationContext(
            run_id=self.run.run_id,
            road=self.run.scenario.road,
            dt_s=self.dt_s,
            decided_step=decided_step,
            effective_step=effective_step_,
            bsms=bsms,
            active_plans=active_plans,
            revision_effective_step=revision_effective_step,
            allow_revision=self.run.mode != "fcfs",
            plan_occupancies=MappingProxyType(plan_occupancies),
            prediction_cache=self._predictions,
        )

    # --- durable state ---------------------------------------------------------------------------

    def chain_entry(self) -> dict[str, Any]:
        return {"op": "chain", "next_seq": self.next_seq, "last_hash": self.last_hash}

    def snapshot_entry(self) -> dict[str, Any]:
        """Everything needed to resume: chain, run, D (with end steps), rejections, counts, latency draws."""
        return {
            "op": "snapshot",
            "next_seq": self.next_seq,
            "last_hash": self.last_hash,
            "run": self.run.model_dump(mode="json") if self.run else None,
            "plans": [
                {"active": p.model_dump(mode="json"), "end_step": self.db.end_step(p.vehicle_id)}
                for p in self.db.snapshot()
            ],
            "rejections": [asdict(r) for r in self.db.rejections[-100:]],
            "counts": {rid: dict(c) for rid, c in self._counts.items()} if self.run else {},
            "draws": self._latency.draws,
            "last_step": self.last_step,
        }

    def apply_entry(self, entry: dict[str, Any]) -> None:
        """Replay one journal entry (see the node's journal) onto this arbiter."""
        op = entry.get("op")
        if op == "chain":
            self.next_seq, self.last_hash = int(entry["next_seq"]), str(entry["last_hash"])
        elif op == "snapshot":
            self.next_seq, self.last_hash = int(entry["next_seq"]), str(entry["last_hash"])
            if entry.get("run"):
                self.start_run(RunInfo.model_validate(entry["run"]))
                for item in entry.get("plans", []):
                    self._restore_plan(ActivePlan.model_validate(item["active"]), int(item["end_step"]))
                for r in entry.get("rejections", []):
                    self.db.restore_rejection(Rejection(**r))
                self._counts = {rid: Counter(c) for rid, c in entry.get("counts", {}).items()}
                self._latency.skip(int(entry.get("draws", 0)))
                self.last_step = int(entry.get("last_step", 0))
        elif op == "decision":
            if self.run is None or entry.get("run_id") != self.run.run_id:
                return
            self._counts.setdefault(self.run.run_id, Counter())[entry["kind"]] += 1
            if entry.get("active"):
                self._restore_plan(ActivePlan.model_validate(entry["active"]), int(entry["end_step"]))
            if entry.get("rejection"):
                self.db.restore_rejection(Rejection(**entry["rejection"]))
            if entry.get("draws") is not None:
                self._latency.skip(int(entry["draws"]) - self._latency.draws)
        elif op == "drop":
            self.db.drop_vehicle(str(entry["vehicle_id"]))
        elif op == "step":
            self.last_step = int(entry["step"])

    def _restore_plan(self, active: ActivePlan, end_step: int) -> None:
        occupancy = active_plan_occupancy(active, self.dt_s, self.limits, self._lane_width)
        self.db.add(active, end_step=end_step, occupancy=occupancy)
