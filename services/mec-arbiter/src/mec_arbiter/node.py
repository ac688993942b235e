"""Zenoh adapter of the arbiter: holds request queries, decides each closed step's batch on one worker thread."""

from __future__ import annotations

import argparse
import logging
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh
from mindcavs_proto import (
    AuditRecord,
    BatchDecided,
    BoundaryPlans,
    Decision,
    Directive,
    HandedPlan,
    IntentRequest,
    Keys,
    RunInfo,
    Tick,
    bus,
    handover_all_regions,
    handover_signer,
    last_chunk,
    region_of,
)
from mindcavs_proto.codec import ENCODING, DecodeError, decode, encode
from mindcavs_proto.security import Envelope, SecurityError, load_identity
from mindcavs_proto.settings import load_settings

from .domain import kernels
from .domain.admission import (
    MALFORMED,
    CertificateEmergencyPermission,
    EmergencyPermission,
    Refusals,
    RunAdmission,
    ScenarioEmergencyPermission,
)
from .domain.desk import Action, Collect, Decide, Drop, Held, Refuse, Reject, Report, StepDesk
from .journal import DropEntry, JournalEntry, StagedEntry
from .reasoners import make_reasoner
from .replay import redecide_record
from .service import ArbiterService, TimedOutcome
from .settings import ArbiterSettings
from .shipper import AuditShipper, ChainHead, signed_bodies
from .spool import AuditSpool
from .state import StateJournal

log = logging.getLogger("mec_arbiter")
M = TypeVar("M", IntentRequest, AuditRecord)

SERVICE = "mec-arbiter"
_POLL_S = 0.1  # how often the worker looks at timeouts when nothing arrives
MAX_PAYLOAD_BYTES = 64 * 1024  # a request larger than this is refused unread (a 16-primitive request is ~5 kB)
# An AuditRecord carries D and the BSMs of the relevant vehicles: ~1 kB per vehicle; 200 nearby is ~0.3 MB.
MAX_REPLAY_PAYLOAD_BYTES = 8 * 1024 * 1024
REPLAY_QUEUE = 1024  # replay queries waiting to be re-decided; more are refused (`internal_error`, busy)


@dataclass(frozen=True)
class RequestArrived:
    """A decoded request and the query its answer goes to."""

    held: Held[zenoh.Query]


@dataclass(frozen=True)
class TickArrived:
    tick: Tick


@dataclass(frozen=True)
class StatusAsked:
    query: zenoh.Query


@dataclass(frozen=True)
class VehicleGone:
    """A vehicle agent's liveliness token disappeared."""

    vehicle_id: str


@dataclass(frozen=True)
class Stop:
    """The node is closing: the worker returns."""


InboxMessage = RequestArrived | TickArrived | StatusAsked | VehicleGone | Stop
_STOP = Stop()


def _decode_query(query: zenoh.Query, model: type[M], limit_bytes: int) -> M:
    """The query's payload as `model`; DecodeError if it is missing, larger than `limit_bytes` or invalid."""
    payload = query.payload
    if payload is None:
        raise DecodeError(f"empty payload: expected an {model.__name__}")
    raw = payload.to_bytes()
    if len(raw) > limit_bytes:
        raise DecodeError(f"payload of {len(raw)} bytes exceeds the limit of {limit_bytes} bytes")
    return decode(model, raw)


class ArbiterNode:
    """Wires the step desk and the arbiter service to the bus: queryables, tick subscriber, audit publisher.

    Zenoh callbacks only decode and enqueue typed inbox messages; one worker thread takes them in queue
    order (decode -> desk -> arbiter -> reply), so the outcome never depends on zenoh's thread scheduling.
    The desk (`domain.desk`) holds the batch protocol; this class only carries out the actions it returns.
    """

    def __init__(
        self,
        settings: ArbiterSettings,
        session: zenoh.Session,
        emergency_permission: Callable[[RunInfo], EmergencyPermission] | None = None,
    ) -> None:
        self.settings = settings
        self.refusals = Refusals()  # counted under `_lock` (zenoh threads count malformed payloads)
        self.session = session
        self.keys = Keys(settings.region)  # the road's: ticks, liveliness, audit, replay
        # this MEC region's own endpoints: requests, status, batch notices, handover (the road's with one region)
        self.mec_keys = Keys(settings.served_region)
        # Raises SecurityError naming the file when a key, certificate or bundle cannot be used.
        self.identity = load_identity(settings.key_file, settings.cert_file, settings.trust_bundle)
        if self.identity.signer is not None and self.identity.signer.subject != settings.mec_id:
            raise SecurityError(f"the certificate {settings.cert_file} is {self.identity.signer.subject!r}'s, "
                                f"not this MEC's ({settings.mec_id!r})")
        # Who may use the emergency class, per run: the vehicle's certificate when requests are verified
        # (a signed request comes from the vehicle it names), else the scenario the conductor announced.
        if emergency_permission is None:
            verifier = self.identity.verifier
            emergency_permission = (ScenarioEmergencyPermission.of if verifier is None
                                    else lambda _run: CertificateEmergencyPermission(verifier))
        self._emergency_permission = emergency_permission
        self._journal = StateJournal(settings.state_dir, settings.mec_id) if settings.state_dir else None
        # Without a state folder the spool is in memory: acks and resends work, a restart loses what is unacked.
        self._spool = AuditSpool(settings.state_dir / f"{settings.mec_id}-spool.sqlite" if settings.state_dir else None)
        self._shipper: AuditShipper | None = None
        self.arbiter = ArbiterService(
            mec_id=settings.mec_id,
            reasoner=make_reasoner(settings),
            limits=settings.limits(),
            config_version=settings.config_version(),
            latency=settings.latency(),
            d_safe_from_scenario=settings.d_safe_m is None,
            joint=settings.joint(),
            region=settings.mec_region,
        )
        self._audit_key = self.keys.audit(settings.mec_id)
        self._lock = threading.Lock()  # the status queryable reads the arbiter from a zenoh thread
        self._inbox: queue.Queue[InboxMessage] = queue.Queue()
        self._backlog: deque[InboxMessage] = deque()  # what arrived while a batch was being collected
        self._directives: dict[int, tuple[Directive, ...]] = {}  # by decided step, until announced
        self.desk: StepDesk[zenoh.Query] = StepDesk(
            batch_wait_s=settings.batch_wait_s,
            unknown_run_wait_s=settings.unknown_run_wait_s,
            unlisted_timeout_s=settings.unlisted_timeout_s,
            expiry_scan_interval_s=_POLL_S,
        )
        self._worker = threading.Thread(target=self._work, name="arbiter-worker")
        # Replays run on their own thread, never on the worker: they read nothing of the live arbiter.
        self._replays: queue.Queue[zenoh.Query | Stop] = queue.Queue(maxsize=REPLAY_QUEUE)
        self._replayer = threading.Thread(target=self._replay_work, name="arbiter-replay")
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        # MEC regions: the neighbours' latest boundary plans by (run id, region), their MEC ids, who is alive
        self._handover_cond = threading.Condition()
        self._handed: dict[tuple[str, str], BoundaryPlans] = {}
        self._neighbour_mec: dict[str, str] = {}
        self._mec_tokens: set[str] = set()
        self.handover_waits_timed_out = 0
        self.handover_sets_received = 0

    def _recover(self) -> None:
        """Rebuild D, the run and the audit chain position from the journal (and spool) a previous process left."""
        if self._journal is None:
            return
        entries = self._journal.load()
        for entry in entries:
            try:
                self.arbiter.apply(entry)
            except Exception:
                log.exception("could not apply journal entry %s", type(entry).__name__)
        if self.arbiter.run is not None:
            self.desk.resume(self.arbiter.run.run_id, self.arbiter.last_step, self._admission(self.arbiter.run))
            log.info(
                "recovered run %s: %d active plan(s), audit chain at seq %d (%d journal entries)",
                self.arbiter.run_id,
                len(self.arbiter.db),
                self.arbiter.next_seq,
                len(entries),
            )
        elif entries:
            log.info("audit chain resumed at seq %d", self.arbiter.next_seq)
        unspooled = self.arbiter.take_unspooled()
        if unspooled:
            # sealed and journaled before their replies; the previous process died before spooling them
            records = [decode(AuditRecord, e.body) for e in unspooled]
            bodies = signed_bodies(self.identity.signer, records, [e.body.encode() for e in unspooled])
            self._spool.put(records, bodies)
            log.info("spooled %d audit record(s) (seq %d..%d) the previous process sealed but did not ship",
                     len(records), records[0].seq, records[-1].seq)
        spooled = self._spool.last()
        if spooled is not None and spooled[0] >= self.arbiter.next_seq:
            # The spool commit comes before the journal's chain entry: the previous process died in between.
            log.info("the audit spool is ahead of the journal: the chain resumes after seq %d", spooled[0])
            self.arbiter.next_seq, self.arbiter.last_hash = spooled[0] + 1, spooled[1]
        self._journal.rewrite(self.arbiter.snapshot_entry())

    def _admission(self, run: RunInfo) -> RunAdmission:
        return RunAdmission.of(run, self._emergency_permission(run))

    def _count_refusal(self, reason: str, offender: str, message: str) -> None:
        """Count a refused input; log it once per offender and reason (a flood must not flood the log)."""
        with self._lock:
            first = self.refusals.count(reason, offender)
        if first:
            log.warning("refused %s from %s: %s (further ones of it are only counted)", reason, offender, message)
        else:
            log.debug("refused %s from %s: %s", reason, offender, message)

    def _journal_append(self, entry: JournalEntry) -> None:
        if self._journal is not None:
            self._journal.append(entry)

    def start(self) -> None:
        """Declare subscriber and queryables, start the worker, then announce liveliness."""
        self._recover()
        self._worker.start()
        self._replayer.start()
        # Audit bursts (a whole batch at once) must not be dropped: block instead of dropping when congested.
        self._audit_pub = self.session.declare_publisher(
            self._audit_key, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._shipper = AuditShipper(
            self.session,
            self.keys,
            self.settings.mec_id,
            self._spool,
            self._audit_pub,
            resend_interval_s=self.settings.resend_interval_s,
            resend_rate_per_s=self.settings.resend_rate_per_s,
            signer=self.identity.signer,
            verifier=self.identity.verifier,
            checkpoint_every=self.settings.checkpoint_every_records,
            checkpoint_interval_s=self.settings.checkpoint_interval_s,
        )
        if self.identity.signer is None:
            log.warning("no ARBITER_KEY_FILE: audit records go out unsigned (a cloud with a trust bundle refuses them)")
        if self.arbiter.next_seq > 0:  # a restart: the recovered head is what the next checkpoint covers
            self._shipper.resume(ChainHead(self.arbiter.next_seq - 1, self.arbiter.last_hash,
                                           self.arbiter.head_run_id()))
        self._shipper.start()
        if not self._spool.durable:
            log.warning("no ARBITER_STATE_DIR: unacknowledged audit records are kept in memory only")
        self._declared = [
            bus.subscribe(self.session, self.keys.tick(), Tick, self._on_tick, identity=self.identity, kind="tick"),
            self.session.declare_queryable(self.mec_keys.arbiter_request_all(), self._on_request),
            self.session.declare_queryable(self.mec_keys.arbiter_status(), self._on_status),
            self.session.declare_queryable(self.keys.arbiter_replay(), self._on_replay),
            self.session.liveliness().declare_subscriber(
                self.keys.alive_all("vehicle-agent"), self._on_liveliness, history=True
            ),
        ]
        if self.settings.mec_region is not None:
            # from the start, before any run: a neighbour's first set of a run can come before this arbiter's tick 0
            self._declared += [
                self.session.liveliness().declare_subscriber(
                    self.keys.alive_all(SERVICE), self._on_mec_liveliness, history=True),
                # a region's set counts only when its own MEC (mec-<region>) signed it: no MEC speaks for another
                bus.subscribe(self.session, handover_all_regions(), BoundaryPlans, self._on_handover,
                              identity=self.identity, kind="handover",
                              subject_of_key=handover_signer),
            ]
            if self.arbiter.run is not None:  # a restart: the neighbours get this region's plans again at once
                self._forget_other_runs()
                self._publish_boundary(self.arbiter.run.run_id, self.arbiter.last_step - 1, restarted=True)
        # Peers that see the token can rely on the subscriber and queryables above.
        self._token = bus.declare_liveliness(self.session, self.keys.alive(SERVICE, self.settings.mec_id))
        log.info(
            "mec-arbiter %s serving region %r (reasoner %s, config %s)",
            self.settings.mec_id,
            self.settings.served_region,
            self.settings.reasoner,
            self.arbiter.config_version,
        )

    def close(self) -> None:
        """Withdraw the token and declarations, stop the worker, answer what is still held, then stop auditing."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared = []
        self._inbox.put(_STOP)
        if self._worker.is_alive():
            self._worker.join(timeout=10.0)
        self._stop_replays()
        for held in self.desk.close():
            self._answer_error(held, "internal_error", "mec-arbiter is shutting down")
        # The worker is done: its last records are spooled and published before the publisher goes.
        if self._shipper is not None:
            self._shipper.close()
        if getattr(self, "_audit_pub", None) is not None:
            self._audit_pub.undeclare()
            self._audit_pub = None
        self._spool.close()
        if self._journal is not None:
            self._journal.close()
        close = getattr(self.arbiter.reasoner, "close", None)
        if close is not None:
            close()

    # --- zenoh callbacks: decode and enqueue only -------------------------------------------------

    def _on_request(self, query: zenoh.Query) -> None:
        try:
            request = _decode_query(query, IntentRequest, MAX_PAYLOAD_BYTES)
        except DecodeError as exc:
            self._count_refusal(MALFORMED, str(query.key_expr), str(exc))
            self._reply_error_now(query, "malformed_request", str(exc))
            return
        except Exception as exc:  # never let a bad query kill the callback thread
            log.exception("could not read request on %s", query.key_expr)
            self._reply_error_now(query, "internal_error", f"could not read request: {exc}")
            return
        key_vehicle_id = last_chunk(query.key_expr)
        attachment = query.attachment
        verdict = self.identity.admit("request", query.payload.to_bytes() if query.payload is not None else b"",
                                      attachment.to_bytes() if attachment is not None else None, key_vehicle_id)
        if not verdict:  # counted and logged by the verifier; the requester learns why
            self._reply_error_now(query, "refused", f"request not signed by {key_vehicle_id}: {verdict.reason}")
            return
        self._inbox.put(RequestArrived(Held(query, request, time.monotonic(), key_vehicle_id)))

    def _on_tick(self, tick: Tick, _key: str) -> None:
        self._inbox.put(TickArrived(tick))

    def _on_mec_liveliness(self, sample: zenoh.Sample) -> None:
        with self._handover_cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._mec_tokens.add(last_chunk(sample.key_expr))
            else:
                self._mec_tokens.discard(last_chunk(sample.key_expr))
            self._handover_cond.notify_all()

    def _on_handover(self, plans: BoundaryPlans, key: str) -> None:
        region = region_of(key)
        if region == self.settings.mec_region:
            return  # its own
        if plans.region != region or plans.mec_id != handover_signer(key):
            self._count_refusal("handover_region_mismatch", plans.mec_id,
                                f"boundary plans of region {plans.region!r} from {plans.mec_id!r} arrived on "
                                f"{region!r}'s key (its MEC is {handover_signer(key)!r})")
            return
        with self._handover_cond:
            held = self._handed.get((plans.run_id, region))
            if held is None or plans.step > held.step or plans.restarted:
                self._handed[(plans.run_id, region)] = plans
                self._neighbour_mec[region] = plans.mec_id
                self.handover_sets_received += 1
                self._handover_cond.notify_all()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._inbox.put(VehicleGone(last_chunk(sample.key_expr)))

    def _on_status(self, query: zenoh.Query) -> None:
        # Answered on the worker, after every tick received before it: the counts then include the
        # batch decided on a run's final tick, which the conductor asks about right after publishing it.
        self._inbox.put(StatusAsked(query))

    def _answer_status(self, query: zenoh.Query) -> None:
        try:
            run_id = query.parameters.get("run_id") or None
            with self._lock:
                status = self.arbiter.status(run_id).model_copy(update={"refusals": self.refusals.as_dict()})
                if self.settings.mec_region is not None:
                    status = status.model_copy(update={"handover": {
                        "handed_plans_in_d": self.arbiter.core.foreign_plan_count,
                        "sets_received": self.handover_sets_received,
                        "waits_timed_out": self.handover_waits_timed_out,
                    }})
            if self.identity.verifier is not None:
                status = status.model_copy(update={"security": self.identity.verifier.snapshot()})
            bus.reply(query, status, identity=self.identity, kind="status")
        except Exception:
            log.exception("status query failed")
        finally:
            query.drop()

    def _on_replay(self, query: zenoh.Query) -> None:
        try:
            self._replays.put_nowait(query)
        except queue.Full:
            self._reply_error_now(query, "internal_error", f"replay is busy ({REPLAY_QUEUE} queries waiting)")

    # --- replay (own thread; pure re-decisions, the live arbiter is never read or written) -----------

    def _replay_work(self) -> None:
        while (query := self._replays.get()) is not _STOP:
            self._answer_replay(query)

    def _answer_replay(self, query: zenoh.Query) -> None:
        try:
            record = _decode_query(query, AuditRecord, MAX_REPLAY_PAYLOAD_BYTES)
            if record.replay is None:
                raise DecodeError(
                    f"record {record.record_id} carries no replay context: it cannot be re-decided exactly "
                    "(use `python -m mec_arbiter.replay --replay-log` for records of older arbiters)"
                )
        except DecodeError as exc:
            log.warning("replay query on %s refused: %s", query.key_expr, exc)
            self._reply_error_now(query, "malformed_request", str(exc))
            return
        except Exception as exc:
            log.exception("could not read replay query on %s", query.key_expr)
            self._reply_error_now(query, "internal_error", f"could not read the record: {exc}")
            return
        try:
            decision = redecide_record(record)
        except Exception as exc:  # a record whose inputs break the arbiter is an answer, not a dead thread
            log.exception("re-deciding %s failed", record.record_id)
            self._reply_error_now(query, "internal_error", f"re-deciding {record.record_id} failed: {exc}")
            return
        try:
            bus.reply(query, decision, identity=self.identity, kind="decision")
        except Exception:
            log.exception("could not send the replay of %s", record.record_id)
        finally:
            query.drop()

    def _stop_replays(self) -> None:
        if not self._replayer.is_alive():
            return
        while True:  # refuse what is still waiting, then stop the thread
            try:
                waiting = self._replays.get_nowait()
            except queue.Empty:
                break
            if waiting is not _STOP:
                self._reply_error_now(waiting, "internal_error", "mec-arbiter is shutting down")
        self._replays.put(_STOP)
        self._replayer.join(timeout=10.0)

    def _reply_error_now(self, query: zenoh.Query, code: str, message: str) -> None:
        try:
            bus.reply_error(query, code, message, identity=self.identity)
        except Exception:
            log.exception("could not send error reply")
        finally:
            query.drop()

    # --- worker: decode -> desk -> arbiter -> reply ------------------------------------------------

    def _work(self) -> None:
        while True:
            message = self._next(_POLL_S)
            if isinstance(message, Stop):
                return
            try:
                match message:
                    case RequestArrived(held):
                        self._do(self.desk.receive(held))
                    case TickArrived(tick):
                        self._handle_tick(tick)
                    case StatusAsked(query):
                        self._answer_status(query)
                    case VehicleGone(vehicle_id):
                        self._drop_vehicle(vehicle_id)
                self._do(self.desk.expire(time.monotonic()))
            except Exception:  # a bug in one step must not stop the arbiter serving the next ones
                log.exception("worker failed on %s", type(message).__name__)

    def _next(self, timeout_s: float) -> InboxMessage | None:
        if self._backlog:
            return self._backlog.popleft()
        try:
            return self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _handle_tick(self, tick: Tick) -> None:
        if tick.run is not None and tick.run.run_id != self.desk.run_id:
            # the old run's rejections come first
            self._do(self.desk.start_run(tick.run.run_id, tick.step, self._admission(tick.run)))
            if self._shipper is not None:
                self._shipper.run_started(tick.run.run_id)  # the previous run's final checkpoint, if it was missed
            with self._lock:
                self.arbiter.start_run(tick.run)
            if self._journal is not None:
                self._journal.rewrite(self.arbiter.snapshot_entry())
            self._forget_other_runs()
        with self._lock:
            current = self.arbiter.on_tick(tick)
        if current and self.arbiter.core.neighbour_regions:
            # every step, so this region hands over step k only after the regions before it did
            self._take_neighbours(tick.step)
        for action in self.desk.tick(self._own_requests(tick), current):
            if isinstance(action, Collect):
                self._do(self._collect(action))
            else:
                self._do([action])
        if current and self.arbiter.core.neighbour_regions:
            self._publish_boundary(tick.run_id, tick.step - 1)
        # every region's arbiter announces every closed batch (the conductor waits for all of them)
        if current and tick.requests_closed and tick.step > 0 and not tick.arbiter_unreachable:
            self._announce(tick)

    def _own_requests(self, tick: Tick) -> Tick:
        """The tick as this region's desk sees it: only the closed requests that were sent to this region."""
        if not tick.requests_closed_regions or self.settings.mec_region is None:
            return tick
        own = tuple(r for r, region in zip(tick.requests_closed, tick.requests_closed_regions, strict=False)
                    if region == self.settings.mec_region)
        return tick.model_copy(update={"requests_closed": own, "requests_closed_regions": ()})

    # --- MEC regions: boundary plans to and from the neighbours --------------------------------------

    def _forget_other_runs(self) -> None:
        """A new run: forget the boundary plans of other runs."""
        run_id = self.arbiter.run_id
        with self._handover_cond:
            for key in [k for k in self._handed if k[0] != run_id]:
                del self._handed[key]

    def _publish_boundary(self, run_id: str, decided_through_step: int, *, restarted: bool = False) -> None:
        """Hand the neighbours this region's plans that reach them, as of the batches decided so far."""
        with self._lock:
            plans = self.arbiter.core.boundary_plans()
        message = BoundaryPlans(
            run_id=run_id, mec_id=self.settings.mec_id, region=self.settings.served_region,
            step=max(-1, decided_through_step), plans=tuple(HandedPlan(active=a, end_step=e) for a, e in plans),
            restarted=restarted,
        )
        try:
            bus.publish(self.session, self.mec_keys.arbiter_handover(), message, block=True,
                        identity=self.identity, kind="handover")
        except Exception:
            log.exception("could not hand over the boundary plans of step %d", decided_through_step)

    def _take_neighbours(self, decided_step: int) -> None:
        """Before deciding the batch of step k: D takes the neighbours' boundary plans as of the batch they
        decided last, deterministically. Regions decide a step in road order, so a neighbour before this
        region must have handed over step k (its decisions of this step), one after it step k - 1.

        Bounded by `handover_wait_s`; while that neighbour's arbiter is not alive (a restart), by
        `handover_hold_s` (the conductor holds the clock meanwhile); a neighbour that restarted hands over what it
        recovered at once, which stands for every step before. On timeout it decides with what it has.
        """
        own = self.arbiter.core.region_index
        neighbours = self.arbiter.core.neighbour_regions
        run_id = self.arbiter.run_id
        if own is None or not neighbours or run_id is None:
            return
        batch_step = decided_step - 1
        needed = {name: batch_step if index < own else batch_step - 1 for index, name in neighbours}
        # a set "as of step -1" holds nothing (no batch was decided before step 0): nothing to wait for
        needed = {name: step for name, step in needed.items() if step >= 0}
        started = time.monotonic()
        with self._handover_cond:
            while True:
                missing = [n for n, step in needed.items() if (held := self._handed.get((run_id, n))) is None
                           or (held.step < step and not held.restarted)]
                if not missing:
                    break
                down = any(self._neighbour_mec.get(n) not in self._mec_tokens for n in missing
                           if n in self._neighbour_mec)
                limit = started + (self.settings.handover_hold_s if down else self.settings.handover_wait_s)
                remaining = limit - time.monotonic()
                if remaining <= 0:
                    self.handover_waits_timed_out += 1
                    log.error("step %d: no boundary plans from region(s) %s within %.1f s: deciding with the last "
                              "ones known", batch_step, ", ".join(missing), time.monotonic() - started)
                    break
                self._handover_cond.wait(min(remaining, 0.5))
            sets = {n: self._handed.get((run_id, n)) for n in needed}
        with self._lock:
            for name, handed in sets.items():
                if handed is not None:
                    self.arbiter.core.take_handover(name, [(h.active, h.end_step) for h in handed.plans])

    def _announce(self, tick: Tick) -> None:
        """Tell the conductor the batch of step k is decided (on Tick(k + 1)), with its directives (often none).

        It lists them in Tick(k + 2), the step from which the yielders can know of them, deterministically.
        """
        directives = self._directives.pop(tick.step, ())
        notice = BatchDecided(
            run_id=tick.run_id, mec_id=self.settings.mec_id, step=tick.step - 1, directives=directives
        )
        try:
            bus.publish(self.session, self.mec_keys.arbiter_batch_decided(), notice, block=True, identity=self.identity,
                        kind="directive")
        except Exception:
            log.exception("could not announce the batch of step %d", tick.step - 1)
        if directives:
            log.info("step %d: directives %s", tick.step - 1, ", ".join(d.directive_id for d in directives))

    def _collect(self, collect: Collect) -> list[Action[zenoh.Query]]:
        """Wait (bounded) for the listed requests still in flight, taking in requests as they come; then the batch."""
        deadline = time.monotonic() + collect.wait_s
        while self.desk.missing(collect) and (remaining := deadline - time.monotonic()) > 0:
            try:
                message = self._inbox.get(timeout=remaining)
            except queue.Empty:
                break
            if isinstance(message, RequestArrived):
                self._do(self.desk.receive(message.held))
            else:
                self._backlog.append(message)  # ticks keep their order; they are handled after this batch
                if isinstance(message, Stop):
                    break
        return self.desk.collected(collect)

    def _do(self, actions: list[Action[zenoh.Query]]) -> None:
        for action in actions:
            match action:
                case Decide(decided_step, batch):
                    self._decide(decided_step, batch)
                case Reject(held, reason, decided_step):
                    self._reject(held, reason, decided_step)
                case Refuse(held, code, message, reason):
                    if reason:
                        self._count_refusal(reason, held.key_vehicle_id or held.request.vehicle_id, message)
                        self._reply_error_now(held.handle, code, message)
                    else:
                        self._answer_error(held, code, message)
                case Drop(held):
                    held.handle.drop()  # no reply: the querier's own (sim-time) timeout stands
                case Report(level, message):
                    log.log(level, "%s", message)

    def _drop_vehicle(self, vehicle_id: str) -> None:
        with self._lock:
            dropped = self.arbiter.drop_vehicle(vehicle_id)
        if dropped:
            self._journal_append(DropEntry(vehicle_id))
            log.info("vehicle %s is gone (liveliness): its active plan was dropped from D", vehicle_id)

    def _decide(self, decided_step: int, batch: tuple[Held[zenoh.Query], ...]) -> None:
        started = time.perf_counter()
        by_id = {h.request.request_id: h for h in batch}
        outcomes: list[TimedOutcome] = []
        staged: list[tuple[AuditRecord, bytes]] = []
        envelopes: dict[int, Envelope] = {}
        try:
            # Each decision is answered as soon as it is made, after its D change and its sealed records are
            # journaled: a vehicle never holds a decision the audit chain could lose. The reply's envelope
            # also signs the decision's record; spooling and publishing the records wait until the batch is
            # answered.
            for outcome in self.arbiter.decide_iter([h.request for h in batch], decided_step=decided_step):
                outcomes.append(outcome)
                if outcome.outcome.directives:
                    self._directives[decided_step] = self._directives.get(decided_step, ()) + outcome.outcome.directives
                self._journal_append(outcome.entry)
                sealed = self._stage(outcome)
                staged.extend(sealed)
                held = by_id.pop(outcome.request.request_id)
                self._reply(held, outcome.decision, sealed[0][0], envelopes)
        except Exception as exc:
            log.exception("deciding the batch of step %d failed", decided_step - 1)
            for held in by_id.values():
                self._answer_error(held, "internal_error", f"arbitration failed: {exc}")
        self._send(staged, envelopes)
        log.info(
            "step %d: decided %d request(s) in %.2f ms: %s",
            decided_step - 1,
            len(outcomes),
            (time.perf_counter() - started) * 1000.0,
            ", ".join(f"{o.request.vehicle_id}={o.kind}" for o in outcomes),
        )
        if self._journal is not None and self._journal.needs_compaction:
            self._journal.rewrite(self.arbiter.snapshot_entry())

    def _reject(self, held: Held[zenoh.Query], reason: str, decided_step: int) -> None:
        with self._lock:
            outcome = self.arbiter.reject_outcome(held.request, reason, decided_step=decided_step)
        self._journal_append(outcome.entry)
        staged = self._stage(outcome)
        envelopes: dict[int, Envelope] = {}
        self._reply(held, outcome.decision, staged[0][0], envelopes)
        self._send(staged, envelopes)

    def _reply(
        self, held: Held[zenoh.Query], decision: Decision, record: AuditRecord, envelopes: dict[int, Envelope]
    ) -> None:
        """Answer with the decision, signed together with its sealed `record` (its envelope kept in `envelopes`)."""
        try:
            payload = encode(decision)
            envelope = self.identity.seal_with_record(payload, record.hash)
            if envelope is not None:
                envelopes[record.seq] = envelope
            bus.reply_encoded(held.handle, payload,
                              envelope.model_dump_json().encode("utf-8") if envelope is not None else None)
        except Exception:
            log.exception("could not reply to %s", held.request.request_id)
        finally:
            held.handle.drop()

    def _stage(self, outcome: TimedOutcome) -> list[tuple[AuditRecord, bytes]]:
        """Seal the outcome's records (next in the chain) and journal them: after this a restart spools them."""
        with self._lock:
            sealed = self.arbiter.seal_all(outcome)
        for record, body in sealed:
            self._journal_append(StagedEntry(record.seq, record.hash, body.decode()))
        return sealed

    def _send(self, staged: list[tuple[AuditRecord, bytes]], envelopes: dict[int, Envelope]) -> None:
        """Spool the staged records (signed, synced), journal that they are, then publish them in order."""
        if not staged:
            return
        assert self._shipper is not None
        records = [record for record, _ in staged]
        signed = self._shipper.commit(records, [body for _, body in staged], envelopes)
        # the chain position: a restart resumes after these and knows they are in the spool
        self._journal_append(self.arbiter.chain_entry())
        self._shipper.send(records, signed)

    def _answer_error(self, held: Held[zenoh.Query], code: str, message: str) -> None:
        log.info("request %s: %s: %s", held.request.request_id, code, message)
        self._reply_error_now(held.handle, code, message)


def _env_help() -> str:
    lines = ["settings (environment variables):"]
    for name, field in ArbiterSettings.model_fields.items():
        lines.append(f"  ARBITER_{name.upper():<24} {field.description or ''} (default: {field.default!r})")
    return "\n".join(lines)


def run(argv: list[str] | None = None) -> int:
    """Entry point: read settings, serve until SIGTERM/SIGINT, close the session, return the exit status."""
    parser = argparse.ArgumentParser(
        prog=SERVICE,
        description="MIND-CAVs MEC arbiter: decides intent requests in lockstep with the simulation.",
        epilog=_env_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.parse_args(argv)
    settings = load_settings(ArbiterSettings, SERVICE)
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # the compiled conflict kernel is loaded from numba's disk cache (or compiled) now, never in a decision
    warm_started = time.perf_counter()
    kernels.warm_up()
    log.info(
        "conflict kernel ready in %.2f s (numba cache: %s)",
        time.perf_counter() - warm_started,
        os.environ.get("NUMBA_CACHE_DIR", "numba's default"),
    )

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    try:
        session = bus.open_session(settings)
    except Exception as exc:
        log.error("cannot open a Zenoh session to %s: %s", settings.zenoh_connect, exc)
        return 1
    try:
        try:
            node = ArbiterNode(settings, session)
        except SecurityError as exc:
            log.error("ARBITER_KEY_FILE / ARBITER_CERT_FILE / ARBITER_TRUST_BUNDLE: %s", exc)
            return 2
        node.start()
        try:
            while not stop.wait(0.5):
                pass
            log.info("stopping")
        finally:
            node.close()
    finally:
        session.close()  # an unclosed session keeps zenoh threads alive and the process from exiting
    return 0
