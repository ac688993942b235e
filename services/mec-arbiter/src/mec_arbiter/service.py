"""The arbiter's service layer: times the core's decisions, seals the audit chain, writes and applies the journal."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from mindcavs_proto import (
    GENESIS_HASH,
    ActivePlan,
    ArbiterStatus,
    AuditRecord,
    CanonicalFragments,
    Decision,
    DecisionKind,
    DirectiveCause,
    IntentRequest,
    RunInfo,
    Tick,
    seal_encoded,
)

from .domain import (
    ActivePlans,
    Arbiter,
    ArbiterLimits,
    ArbitrationContext,
    JointPolicy,
    LatencyParams,
    Outcome,
    Reasoner,
)
from .journal import ChainEntry, DecisionEntry, DropEntry, JournalEntry, PlanInD, SnapshotEntry, StagedEntry

SNAPSHOT_REJECTIONS = 100  # the latest rejections a snapshot keeps (D's memory of them is informative only)


@dataclass(frozen=True)
class TimedOutcome:
    """A core outcome with its timing: what the node replies, journals, then seals into an audit record."""

    outcome: Outcome
    arbitration_ms: float  # wall time the core took for it
    wall_time_unix_s: float  # when it was made

    @property
    def request(self) -> IntentRequest:
        return self.outcome.request

    @property
    def decision(self) -> Decision:
        return self.outcome.decision

    @property
    def kind(self) -> DecisionKind:
        return self.outcome.kind

    @property
    def entry(self) -> DecisionEntry:
        """The journal entry of what it changed in D."""
        o = self.outcome
        changed = o.committed is not None or o.rejection is not None
        return DecisionEntry(
            kind=o.kind,
            run_id=o.request.run_id,
            draws=o.draws,
            vehicle_id=o.request.vehicle_id if changed else None,
            active=o.committed,
            end_step=o.end_step,
            rejection=o.rejection,
            yields=tuple(PlanInD(active, end) for active, end in o.yields),
        )


class ArbiterService:
    """One MEC's arbiter as the node uses it: the decision core (`core`) plus timing, the audit chain and the journal.

    The audit sequence number and hash chain run for the lifetime of the MEC (across runs and, with the node's
    journal, restarts). Not thread-safe: the node drives it from a single worker thread.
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
        joint: JointPolicy | None = None,
        region: str | None = None,
    ) -> None:
        self.core = Arbiter(
            mec_id, reasoner, limits, latency, d_safe_from_scenario=d_safe_from_scenario, keep_replay=keep_replay,
            joint=joint, region=region,
        )
        self.mec_id = mec_id
        self.config_version = config_version
        self._wall_clock = wall_clock
        self.next_seq = 0
        self.last_hash = GENESIS_HASH
        # canonical JSON of the plans and BSMs that consecutive audit records share (same bytes, made once)
        self._fragments = CanonicalFragments()
        self.yield_records: list[AuditRecord] = []  # the yielders' records `decide_batch` sealed (tests, benches)
        self._unspooled: list[StagedEntry] = []  # applied from a journal: staged, no later chain entry covers them

    # --- the core, as the node and the tests reach it ----------------------------------------------

    @property
    def reasoner(self) -> Reasoner:
        return self.core.reasoner

    @property
    def run(self) -> RunInfo | None:
        return self.core.run

    @property
    def run_id(self) -> str | None:
        return self.core.run_id

    def head_run_id(self) -> str | None:
        """The run of the chain's last record: the current run once it has decided anything (records are sealed
        in order, and a run's come after every earlier run's), else not known from what a restart recovers."""
        run = self.core.run
        if run is not None and sum(self.core.counts.get(run.run_id, {}).values()) > 0:
            return run.run_id
        return None

    @property
    def db(self) -> ActivePlans:
        return self.core.db

    @property
    def limits(self) -> ArbiterLimits:
        return self.core.limits

    @property
    def last_step(self) -> int:
        return self.core.last_step

    def start_run(self, run_info: RunInfo) -> None:
        self.core.start_run(run_info)

    def on_tick(self, tick: Tick) -> bool:
        return self.core.on_tick(tick)

    def drop_vehicle(self, vehicle_id: str) -> bool:
        return self.core.drop_vehicle(vehicle_id)

    def restore(self, active: ActivePlan, end_step: int) -> None:
        """Seed D with an approved plan (see `Arbiter.restore`)."""
        self.core.restore(active, end_step)

    def order(self, requests: Iterable[IntentRequest], decided_step: int) -> list[IntentRequest]:
        return self.core.order(requests, decided_step)

    def context(
        self, decided_step: int, ack_effective_step: int, revision_effective_step: int | None = None
    ) -> ArbitrationContext:
        return self.core.context(decided_step, ack_effective_step, revision_effective_step)

    def status(self, run_id: str | None = None) -> ArbiterStatus:
        return self.core.status(run_id)

    # --- deciding, timed ---------------------------------------------------------------------------

    def decide_iter(self, requests: Iterable[IntentRequest], decided_step: int) -> Iterator[TimedOutcome]:
        """The core's decisions of one step, one at a time, timed (seal each, in order, with `seal`)."""
        decisions = self.core.decide_iter(requests, decided_step)
        while True:
            started = time.perf_counter()
            outcome = next(decisions, None)
            if outcome is None:
                return
            yield self._timed(outcome, started)

    def decide_batch(self, requests: Iterable[IntentRequest], decided_step: int) -> list[tuple[Decision, AuditRecord]]:
        """Decide the requests of one step in order, each with its sealed audit record (and its yielders' records)."""
        out: list[tuple[Decision, AuditRecord]] = []
        for timed in self.decide_iter(requests, decided_step):
            records = [record for record, _ in self.seal_all(timed)]
            out.append((timed.decision, records[0]))
            self.yield_records.extend(records[1:])
        return out

    def reject_outcome(self, request: IntentRequest, reason: str, decided_step: int) -> TimedOutcome:
        """NACK a request outside the normal batch path (see `Arbiter.reject`), timed, not sealed."""
        started = time.perf_counter()
        return self._timed(self.core.reject(request, reason, decided_step), started)

    def reject(self, request: IntentRequest, reason: str, decided_step: int) -> tuple[Decision, AuditRecord]:
        """`reject_outcome`, with its sealed record."""
        timed = self.reject_outcome(request, reason, decided_step)
        return timed.decision, self.seal(timed)

    def _timed(self, outcome: Outcome, started: float) -> TimedOutcome:
        return TimedOutcome(outcome, (time.perf_counter() - started) * 1000.0, self._wall_clock())

    # --- sealing -----------------------------------------------------------------------------------

    def seal(self, timed: TimedOutcome) -> AuditRecord:
        """The decision's audit record, next in the hash chain (call in decision order)."""
        return self.seal_encoded(timed)[0]

    def seal_encoded(self, timed: TimedOutcome) -> tuple[AuditRecord, bytes]:
        """`seal`, with the record's stored form (sorted-key JSON, hash included) made from the same pieces."""
        return self.seal_all(timed)[0]

    def seal_all(self, timed: TimedOutcome) -> list[tuple[AuditRecord, bytes]]:
        """The decision's record, then one record per directive issued with it (each yielder's own), sealed in order.

        A yielder's record carries the causing request's intent, plan, observation, context and replay (what
        re-deciding needs), its own vehicle id, the directive id as request id, the yield plan as approved
        plan, the directive's rationale, and `caused_by` linking it to the request.
        """
        out = [self._seal_one(timed, timed.outcome.decision)]
        o = timed.outcome
        for directive in o.directives:
            decision = o.decision.model_copy(
                update={
                    "request_id": directive.directive_id,
                    "vehicle_id": directive.vehicle_id,
                    "approved_plan": directive.approved_plan,
                    "effective_step": directive.effective_step,
                    "rationale": directive.rationale,
                    "directive_ids": (),
                }
            )
            cause = DirectiveCause(request_id=directive.caused_by_request_id, vehicle_id=directive.caused_by_vehicle_id)
            out.append(self._seal_one(timed, decision, cause))
        return out

    def _seal_one(
        self, timed: TimedOutcome, decision: Decision, cause: DirectiveCause | None = None
    ) -> tuple[AuditRecord, bytes]:
        outcome = timed.outcome
        request = outcome.request
        seq = self.next_seq
        record, body = seal_encoded(
            AuditRecord(
                record_id=f"{self.mec_id}:{seq}",
                mec_id=self.mec_id,
                seq=seq,
                run_id=request.run_id,
                request_id=decision.request_id,
                vehicle_id=decision.vehicle_id,
                kind=decision.kind,
                step=decision.decided_step,
                sim_time_s=round(decision.decided_step * self.core.dt_s, 9),
                effective_step=decision.effective_step,
                wall_time_unix_s=timed.wall_time_unix_s,
                arbitration_latency_ms=timed.arbitration_ms,
                reasoner=decision.reasoner,
                config_version=self.config_version,
                intent=request.intent,
                plan=request.plan,
                approved_plan=decision.approved_plan,
                observation=request.observation,
                rationale=decision.rationale,
                verdict=decision.verdict,
                context=outcome.context_plans,
                replay=outcome.replay,
                caused_by=cause,
                prev_hash=self.last_hash,
            ),
            self._fragments,
        )
        self.next_seq = seq + 1
        self.last_hash = record.hash
        return record, body

    # --- the journal -------------------------------------------------------------------------------

    def chain_entry(self) -> ChainEntry:
        return ChainEntry(self.next_seq, self.last_hash)

    def take_unspooled(self) -> list[StagedEntry]:
        """The staged records the applied journal holds that no later chain entry covers (then forgotten here)."""
        out, self._unspooled = self._unspooled, []
        return out

    def snapshot_entry(self) -> SnapshotEntry:
        """Everything needed to resume: chain, run, D (with end steps), rejections, counts, latency draws."""
        core = self.core
        if core.run is None:
            return SnapshotEntry(self.next_seq, self.last_hash, draws=core.draws, last_step=core.last_step)
        ends = core.db.end_steps_by_vehicle()
        # handed-over plans are the neighbour's: it hands them again after a restart
        plans = tuple(PlanInD(p, ends[p.vehicle_id]) for p in core.db.snapshot() if not core.is_foreign(p.vehicle_id))
        return SnapshotEntry(
            next_seq=self.next_seq,
            last_hash=self.last_hash,
            run=core.run,
            plans=plans,
            rejections=core.db.rejections[-SNAPSHOT_REJECTIONS:],
            counts={rid: dict(c) for rid, c in core.counts.items()},
            draws=core.draws,
            last_step=core.last_step,
        )

    def apply(self, entry: JournalEntry) -> None:
        """Replay one journal entry onto this arbiter (a restart rebuilds D, counts, chain and latency stream)."""
        core = self.core
        match entry:
            case ChainEntry(next_seq, last_hash):
                self.next_seq, self.last_hash = next_seq, last_hash
                self._unspooled = [e for e in self._unspooled if e.seq >= next_seq]
            case StagedEntry(seq, record_hash):
                self.next_seq, self.last_hash = seq + 1, record_hash
                self._unspooled.append(entry)
            case SnapshotEntry():
                self.next_seq, self.last_hash = entry.next_seq, entry.last_hash
                self._unspooled = [e for e in self._unspooled if e.seq >= entry.next_seq]
                if entry.run is not None:
                    core.start_run(entry.run)
                    for plan in entry.plans:
                        core.restore(plan.active, plan.end_step)
                    for rejection in entry.rejections:
                        core.restore_rejection(rejection)
                    core.counts = {rid: Counter(c) for rid, c in entry.counts.items()}
                    core.skip_draws(entry.draws)
                    core.last_step = entry.last_step
            case DecisionEntry():
                if core.run is None or entry.run_id != core.run.run_id:
                    return
                core.counts.setdefault(core.run.run_id, Counter())[entry.kind] += 1
                if entry.active is not None and entry.end_step is not None:
                    core.restore(entry.active, entry.end_step)
                if entry.rejection is not None:
                    core.restore_rejection(entry.rejection)
                for plan in entry.yields:
                    core.restore(plan.active, plan.end_step)
                if entry.draws is not None:
                    core.skip_draws(entry.draws)
            case DropEntry(vehicle_id):
                core.drop_vehicle(vehicle_id)
