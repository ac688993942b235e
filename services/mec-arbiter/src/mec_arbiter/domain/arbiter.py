"""The pure decision core of one MEC: a run's D and BSMs, the batch order, arbitration, commit into D."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from functools import cache
from types import MappingProxyType

import numpy as np
from mindcavs_proto import (
    BSM,
    ActivePlan,
    ArbiterStatus,
    Decision,
    DecisionKind,
    Directive,
    IntentRequest,
    Plan,
    ReplayContext,
    RunInfo,
    Tick,
    ValidatorVerdict,
    make_decision,
)

from .active_plans import ActivePlans, Rejection
from .arbitration import ARBITER_REASONER
from .context import ArbiterLimits, ArbitrationContext, active_plan_from
from .joint import JointPolicy, JointRevision, arbitrate_jointly, directive_of, is_directive_id
from .latency import LatencyDraw, LatencyModel, LatencyParams, effective_step
from .occupancy import Occupancy
from .priority import in_priority_order
from .reasoner import Reasoner
from .replay import limits_dict
from .validator import BSM_TABLE_KEY, BsmTable, active_plan_occupancy, reach_at_m, relevant_vehicles

log = logging.getLogger(__name__)

KINDS: tuple[DecisionKind, ...] = ("ACK", "PLAN", "NACK")
FCFS_SALT = 0xFCF5  # mixed into the FCFS arrival-order seed so it is independent of the latency stream


def _x_span(active: ActivePlan, occupancy: Occupancy | None) -> tuple[float, float]:
    """The longitudinal span [lo, hi] the plan's occupancy covers (its start position without one)."""
    if occupancy is None or len(occupancy) == 0:
        return active.start_x_m, active.start_x_m
    return float(np.min(occupancy.s_m)), float(np.max(occupancy.s_m))


class NoRunError(RuntimeError):
    """A batch was given before any run started."""


@dataclass(frozen=True)
class Outcome:
    """One decision of the core and what it changed in D (the service layer times, journals and seals it)."""

    request: IntentRequest
    decision: Decision
    context_plans: tuple[ActivePlan, ...]  # D as the decision saw it (the audit record's context)
    replay: ReplayContext | None
    committed: ActivePlan | None = None  # the plan added to D (ACK / PLAN)
    end_step: int | None = None  # ... and its last step in D
    rejection: Rejection | None = None  # what D remembers of a NACK of the current run
    draws: int | None = None  # latency draws of the run so far (None: the decision drew none)
    # Joint revision: the directives issued with this decision and the yield plans they put into D (same order)
    directives: tuple[Directive, ...] = ()
    yields: tuple[tuple[ActivePlan, int], ...] = ()

    @property
    def kind(self) -> DecisionKind:
        return self.decision.kind

    @property
    def approved(self) -> Plan | None:
        return self.decision.approved_plan

    @property
    def decided_step(self) -> int:
        return self.decision.decided_step

    @property
    def effective_step(self) -> int:
        return self.decision.effective_step


class Arbiter:
    """One MEC's decision core: the current run, D, the latest BSMs, the latency stream and decision counts.

    Pure (no clock, no I/O) and not thread-safe: the node drives it from a single worker thread through
    the service layer (`mec_arbiter.service`), which times, journals and seals what it decides.
    """

    def __init__(
        self,
        mec_id: str,
        reasoner: Reasoner,
        limits: ArbiterLimits,
        latency: LatencyParams | None = None,
        *,
        d_safe_from_scenario: bool = False,
        keep_replay: bool = True,
        joint: JointPolicy | None = None,
        region: str | None = None,
    ) -> None:
        self.mec_id = mec_id
        # The MEC region this arbiter serves when the run's road has several (None: it serves the whole road).
        self.region = region
        self._region_index: int | None = None  # its index in the current run's regions
        self._foreign: dict[str, str] = {}  # vehicle id -> region whose arbiter approved the plan D holds for it
        self.joint = joint if joint is not None else JointPolicy()
        self.reasoner = reasoner
        self.latency_params = latency or LatencyParams()
        self._base_limits = limits
        self._d_safe_from_scenario = d_safe_from_scenario
        self.keep_replay = keep_replay
        self.limits = limits
        self.run: RunInfo | None = None
        self.dt_s = 0.1
        self.db = ActivePlans(self.dt_s)
        self._bsms: dict[str, BSM] = {}
        # other vehicles' predictions, reused by the decisions of one tick (see `predict_others`)
        self._predictions: dict[str, tuple] = {}
        self._limits_cache: tuple[tuple, dict[str, float | int]] | None = None
        self._latency = LatencyModel.from_params(0, self.latency_params)
        self.counts: dict[str, Counter[str]] = {}  # decisions by run id and kind
        self.last_step = 0
        self._table: tuple[dict[str, BSM], BsmTable] | None = None  # (the BSMs it was made of, the table)
        self._emergency: set[str] = set()  # vehicles that sent an emergency-class request this run
        self._yielded_at: dict[str, list[int]] = {}  # decided steps of the directives each vehicle was given
        self._batch_vehicles: frozenset[str] = frozenset()

    @property
    def run_id(self) -> str | None:
        return self.run.run_id if self.run else None

    @property
    def mode(self) -> str:
        return self.run.mode if self.run else "mind"

    @property
    def draws(self) -> int:
        """Latency draws of the current run so far."""
        return self._latency.draws

    def start_run(self, run_info: RunInfo) -> None:
        """Reset the per-run state (D, BSMs, latency generator, counters) for a new run."""
        self.run = run_info
        self.dt_s = run_info.scenario.dt_s
        self.limits = (
            replace(self._base_limits, d_safe_m=run_info.scenario.d_safe_m)
            if self._d_safe_from_scenario
            else self._base_limits
        )
        self.db = ActivePlans(self.dt_s)
        self._bsms = {}
        self._predictions = {}
        self._latency = LatencyModel.from_params(run_info.seed, self.latency_params)
        self.counts[run_info.run_id] = Counter()
        self.last_step = 0
        self._emergency = set()
        self._yielded_at = {}
        self._foreign = {}
        regions = run_info.scenario.regions
        self._region_index = (
            regions.names.index(self.region) if regions is not None and self.region in regions.names else None
        )
        if regions is not None and self._region_index is None:
            log.error("run %s has regions %s but this arbiter serves %r: it decides without its neighbours' plans",
                      run_info.run_id, ", ".join(regions.names), self.region)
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
        for vehicle_id in [v for v in self._foreign if v not in self.db]:
            del self._foreign[vehicle_id]
        return True

    def drop_vehicle(self, vehicle_id: str) -> bool:
        """Forget a vehicle's active plan (its agent's liveliness token went away); True if it had one."""
        self._foreign.pop(vehicle_id, None)
        return self.db.drop_vehicle(vehicle_id) is not None

    # --- MEC regions -----------------------------------------------------------------------------

    @property
    def neighbour_regions(self) -> tuple[tuple[int, str], ...]:
        """(index, name) of the regions next to this arbiter's in the current run (none with one region)."""
        regions = self.run.scenario.regions if self.run is not None else None
        if regions is None or self._region_index is None:
            return ()
        return tuple((i, regions.names[i]) for i in regions.neighbours(self._region_index))

    @property
    def region_index(self) -> int | None:
        return self._region_index

    @property
    def foreign_plan_count(self) -> int:
        return len(self._foreign)

    def is_foreign(self, vehicle_id: str) -> bool:
        """Whether D's plan for the vehicle was approved by a neighbouring region's arbiter (handed over)."""
        return vehicle_id in self._foreign

    def boundary_plans(self) -> tuple[tuple[ActivePlan, int], ...]:
        """This arbiter's own plans in D (not handed-over ones) that come within the overlap of a neighbour,
        by vehicle id, with their end steps: what the neighbours must know before deciding near the boundary."""
        regions = self.run.scenario.regions if self.run is not None else None
        if regions is None or self._region_index is None:
            return ()
        neighbours = regions.neighbours(self._region_index)
        margin_m = self._handover_margin_m(regions.overlap_m)
        ends = self.db.end_steps_by_vehicle()
        occupancies = self.db.occupancies_by_vehicle()
        out = []
        for active in self.db.snapshot():
            if active.vehicle_id in self._foreign:
                continue
            lo_m, hi_m = _x_span(active, occupancies.get(active.vehicle_id))
            if any(regions.reaches(i, lo_m, hi_m, margin_m) for i in neighbours):
                out.append((active, ends[active.vehicle_id]))
        return tuple(out)

    def _handover_margin_m(self, overlap_m: float) -> float:
        """The overlap, or more when a rule can bite further (headway at the fastest speed around): plans that
        could conflict always reach each other's regions, whatever overlap the scenario sets."""
        road = self.run.scenario.road if self.run is not None else None
        v_max = max([road.speed_limit_mps if road else 0.0, *(b.speed_mps for b in self._bsms.values())])
        return max(overlap_m, reach_at_m(self.limits, v_max))

    def take_handover(self, from_region: str, plans: Iterable[tuple[ActivePlan, int]]) -> None:
        """Make D hold the neighbour `from_region`'s current set of boundary plans (`boundary_plans` there).

        Its earlier plans missing from the set are dropped (ended or replaced there). A handed plan replaces
        what D holds for that vehicle unless D's plan started later (the vehicle asked again meanwhile, here or
        elsewhere); plans that do not reach this region are not kept.
        """
        regions = self.run.scenario.regions if self.run is not None else None
        if regions is None or self._region_index is None:
            return
        margin_m = self._handover_margin_m(regions.overlap_m)
        given = {active.vehicle_id: (active, end) for active, end in plans}
        for vehicle_id in [v for v, r in self._foreign.items() if r == from_region and v not in given]:
            del self._foreign[vehicle_id]
            self.db.drop_vehicle(vehicle_id)
        for vehicle_id in sorted(given):
            active, end_step = given[vehicle_id]
            if end_step < self.last_step:
                continue
            held = self.db.get(vehicle_id)
            if held is not None and (held == active or held.start_step > active.start_step or (
                    held.start_step == active.start_step and vehicle_id not in self._foreign)):
                continue  # D's own or later plan stands
            occupancy = active_plan_occupancy(active, self.dt_s, self.limits, self._lane_width)
            lo_m, hi_m = _x_span(active, occupancy)
            if not regions.reaches(self._region_index, lo_m, hi_m, margin_m):
                if self._foreign.get(vehicle_id) == from_region:
                    del self._foreign[vehicle_id]
                    self.db.drop_vehicle(vehicle_id)
                continue
            self.db.add(active, end_step=end_step, occupancy=occupancy)
            self._foreign[vehicle_id] = from_region

    def restore(self, active: ActivePlan, end_step: int) -> None:
        """Put `active` into D until `end_step` inclusive, as if it had been approved (journal, tests, benches)."""
        occupancy = active_plan_occupancy(active, self.dt_s, self.limits, self._lane_width)
        self.db.add(active, end_step=end_step, occupancy=occupancy)

    def restore_rejection(self, rejection: Rejection) -> None:
        self.db.restore_rejection(rejection)

    def skip_draws(self, draws: int) -> None:
        """Advance the run's latency stream to `draws` draws (a restart resumes it where it was)."""
        self._latency.skip(draws - self._latency.draws)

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

    def decide_iter(self, requests: Iterable[IntentRequest], decided_step: int) -> Iterator[Outcome]:
        """Decide one step's requests in order, one outcome at a time; earlier approvals are in D for later ones."""
        if self.run is None:
            raise NoRunError("no run has started: a tick with `run` must come first")
        ordered = self.order(requests, decided_step)
        # a vehicle with its own request in this batch is never asked to yield in it (its own decision may move it)
        self._batch_vehicles = frozenset(r.vehicle_id for r in ordered)
        try:
            for index, request in enumerate(ordered):
                pending = self._pending_directive(request.vehicle_id, decided_step)
                if pending is not None:
                    yield self.reject(request, f"a directive for it takes effect at step {pending}", decided_step)
                    continue
                yield self._decide(request, decided_step, index, len(ordered))
        finally:
            self._batch_vehicles = frozenset()

    def _pending_directive(self, vehicle_id: str, decided_step: int) -> int | None:
        """The effective step of a directive of this vehicle that has not taken effect yet (then it may not ask).

        Its agent switches to the yield at that step whatever it asked for meanwhile; D must agree with it.
        """
        active = self.db.get(vehicle_id)
        if active is not None and is_directive_id(active.request_id) and active.start_step > decided_step:
            return active.start_step
        return None

    def _not_yielding(self, context: ArbitrationContext, decided_step: int) -> frozenset[str]:
        """The relevant vehicles that may not be asked to yield now: emergency, in this batch, over budget,
        or already yielding."""
        window = int(round(self.joint.budget_window_s / self.dt_s))
        out: set[str] = set()
        for vehicle_id in set(context.bsms) | {p.vehicle_id for p in context.active_plans}:
            recent = [s for s in self._yielded_at.get(vehicle_id, ()) if s > decided_step - window]
            active = self.db.get(vehicle_id)
            if (
                vehicle_id in self._emergency
                or vehicle_id in self._foreign  # its plan is a neighbouring region's to revise
                or vehicle_id in self._batch_vehicles
                or len(recent) >= self.joint.budget
                or (active is not None and is_directive_id(active.request_id))
            ):
                out.add(vehicle_id)
        return frozenset(out)

    def reject(self, request: IntentRequest, reason: str, decided_step: int) -> Outcome:
        """NACK a request outside the normal batch path (never listed by a tick, run ended).

        Uses the nominal NACK latency without a draw, so such timing accidents do not shift the seeded
        latency stream of the regular decisions.
        """
        current = request.run_id == self.run_id
        context_plans = self.db.snapshot() if current else ()
        latency_s = self.latency_params.nack_s
        rationale = f"rejected: {reason}"
        rejection = self.db.record_rejection(request, rationale) if current else None
        replay = self._replay_context(request, decided_step, (), 0.0, ARBITER_REASONER, None, 0, 1)
        decision = self._decision(
            request,
            kind="NACK",
            approved_plan=None,
            decided_step=decided_step,
            effective_step=effective_step(decided_step, latency_s, self.dt_s, request.step),
            modelled_latency_s=latency_s,
            rationale=rationale,
            reasoner=ARBITER_REASONER,
            verdict=ValidatorVerdict(ok=False, reasons=(reason,)),
        )
        return Outcome(request, decision, context_plans, replay, rejection=rejection)

    def _decide(self, request: IntentRequest, decided_step: int, index: int, size: int) -> Outcome:
        assert self.run is not None
        draw = self._latency.draw()  # exactly one draw per decision, whatever its outcome
        context = self._context_of_relevant(
            request,
            decided_step,
            self._effective(draw, "ACK", decided_step, request),
            self._effective(draw, "PLAN", decided_step, request),
        )
        before = context.active_plans
        if request.intent.priority_class == "emergency":
            self._emergency.add(request.vehicle_id)
        # Who may not be asked to yield: made only when a joint search runs, before anything is committed (a
        # joint result below implies it was made then; `cache` keeps that value for the replay context).
        not_yielding_now = cache(
            lambda: self._not_yielding(context, decided_step) if self.joint.enabled else frozenset()
        )
        policy = self.joint if self.run.mode == "mind" else None
        result, joint = arbitrate_jointly(request, context, self.limits, self.reasoner, policy, not_yielding_now)
        kind = result.kind
        committed: ActivePlan | None = None
        end_step: int | None = None
        rejection: Rejection | None = None
        if result.plan is not None:
            final_context = context if kind == "ACK" else context.for_revision()
            committed, end_step = self._commit(request, result.plan, final_context)
        else:
            rejection = self.db.record_rejection(request, result.rationale)
        directives: tuple[Directive, ...] = ()
        yields: tuple[tuple[ActivePlan, int], ...] = ()
        if joint is not None:
            directives, yields = self._commit_yield(request, joint, decided_step, draw)
        reasoner_name = result.reasoner or self.reasoner.name
        replay = self._replay_context(
            request,
            decided_step,
            tuple(context.bsms[v] for v in sorted(context.bsms)),
            draw.jitter_s,
            reasoner_name,
            result.raw_output,
            index,
            size,
        )
        decision = self._decision(
            request,
            kind=kind,
            approved_plan=result.plan,
            decided_step=decided_step,
            effective_step=self._effective(draw, kind, decided_step, request),
            modelled_latency_s=draw.latency_s(kind),
            rationale=result.rationale,
            reasoner=reasoner_name,
            verdict=result.verdict,
            directive_ids=tuple(d.directive_id for d in directives),
        )
        if joint is not None and replay is not None:
            relevant = set(context.bsms) | {p.vehicle_id for p in before}
            replay = replay.model_copy(
                update={"joint": self.joint.as_dict(), "not_yielding": tuple(sorted(not_yielding_now() & relevant))}
            )
        return Outcome(
            request, decision, before, replay, committed, end_step, rejection, self._latency.draws, directives, yields
        )

    def _commit_yield(
        self,
        request: IntentRequest,
        joint: JointRevision,
        decided_step: int,
        draw: LatencyDraw,
    ) -> tuple[tuple[Directive, ...], tuple[tuple[ActivePlan, int], ...]]:
        """Put the yield plan into D (replacing the yielder's plan) and make its directive."""
        active, occupancy = joint.yield_active, joint.yield_occupancy
        self.db.add(active, end_step=occupancy.end_step, occupancy=occupancy)
        self._yielded_at.setdefault(joint.yielder_id, []).append(decided_step)
        directive = directive_of(request, joint, decided_step, self._effective(draw, "PLAN", decided_step, request))
        return (directive,), ((active, occupancy.end_step),)

    def _decision(self, request: IntentRequest, **fields) -> Decision:
        decision = make_decision(
            request_id=request.request_id, run_id=request.run_id, vehicle_id=request.vehicle_id, mec_id=self.mec_id,
            **fields,
        )
        self.counts.setdefault(request.run_id, Counter())[decision.kind] += 1
        return decision

    def _context_of_relevant(
        self, request: IntentRequest, decided_step: int, ack_effective_step: int, revision_effective_step: int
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
            decided_step, ack_effective_step, revision_effective_step, MappingProxyType(self._bsms), (), {}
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

    def _commit(self, request: IntentRequest, plan: Plan, context: ArbitrationContext) -> tuple[ActivePlan, int]:
        active = active_plan_from(request, plan, context)
        self._foreign.pop(request.vehicle_id, None)  # it asked here: the plan is this region's now
        # The occupancy's end covers a lane change that runs past the last primitive.
        occupancy = active_plan_occupancy(active, self.dt_s, self.limits, self._lane_width)
        self.db.add(active, end_step=occupancy.end_step, occupancy=occupancy)
        return active, occupancy.end_step

    @property
    def _lane_width(self) -> float:
        return self.run.scenario.road.lane_width_m if self.run else 4.0

    # --- read-outs -------------------------------------------------------------------------------

    def status(self, run_id: str | None = None) -> ArbiterStatus:
        """Decision counts of `run_id` (default: the current run) and the size of D if it is the current run."""
        rid = run_id or self.run_id
        counts = self.counts.get(rid or "", Counter())
        return ArbiterStatus(
            mec_id=self.mec_id,
            run_id=rid,
            decisions={kind: counts[kind] for kind in KINDS},
            active_plans=len(self.db) if rid is not None and rid == self.run_id else 0,
        )

    def context(
        self, decided_step: int, ack_effective_step: int, revision_effective_step: int | None = None
    ) -> ArbitrationContext:
        """The context a decision at `decided_step` taking effect at `ack_effective_step` is taken against."""
        return self._context_with(
            decided_step,
            ack_effective_step,
            revision_effective_step,
            MappingProxyType(dict(self._bsms)),
            self.db.snapshot(),
            self.db.occupancies(),
        )

    def _context_with(
        self,
        decided_step: int,
        ack_effective_step: int,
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
            effective_step=ack_effective_step,
            bsms=bsms,
            active_plans=active_plans,
            revision_effective_step=revision_effective_step,
            allow_revision=self.run.mode != "fcfs",
            plan_occupancies=MappingProxyType(plan_occupancies),
            prediction_cache=self._predictions,
        )
