"""Never lost, arbiter side: spool every audit record before publishing it, drop it when acknowledged, resend the rest.

After a batch's replies have gone out the worker ships its records: committed to the spool (`commit`), then
published (`send`, BLOCK). The cloud publishes an `AuditAck` on `audit-ack/<mec_id>` after its commits and
periodically; each one drops what it covers from the spool. Unacknowledged records are resent, in seq order and
at a bounded rate, when cloud-audit's liveliness token appears (after asking it what it already has) and every
`resend_interval_s` while it is alive (only those not sent within the interval). See docs/arbitration.md §8.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import zenoh
from mindcavs_proto import (
    AuditAck,
    AuditCheckpoint,
    AuditRecord,
    Keys,
    RunResult,
    SignedAuditAck,
    SignedCheckpoint,
    bus,
    last_chunk,
    signed_record_bytes,
)
from mindcavs_proto.codec import encode
from mindcavs_proto.security import Envelope, Reason, Signer, Verifier, message_digest, record_digest

from .spool import AuditSpool

log = logging.getLogger(__name__)

CLOUD_SERVICE = "cloud-audit"
ACK_QUERY_TIMEOUT_S = 1.0  # asking the cloud what it has on reconnect; no answer = resend everything
CHUNK = 64  # records read from the spool per resend step (acks are applied between chunks)
CHECKPOINTS_KEPT = 8  # latest checkpoints republished when cloud-audit reappears (one per recent run)
_STOP = object()
AckMessage = SignedAuditAck | AuditAck  # signed by cloud-audit, or bare from one without a key


def signed_bodies(
    signer: Signer | None, records: list[AuditRecord], bodies: list[bytes],
    envelopes: Mapping[int, Envelope] | None = None,
) -> list[bytes]:
    """The records' stored forms in their MEC-signed envelopes (as they are if there is no signer).

    `envelopes` (by seq): envelopes already made for some records (a decision and its record signed at once);
    the others are signed here.
    """
    if signer is None:
        return bodies
    made = envelopes or {}
    return [
        signed_record_bytes(made.get(r.seq) or signer.sign("audit-record", record_digest(r.hash)), b)
        for r, b in zip(records, bodies, strict=True)
    ]


@dataclass(frozen=True)
class _Cloud:
    """cloud-audit's liveliness token appeared (alive) or went away."""

    alive: bool
    key: str


@dataclass
class ShipperStats:
    published: int = 0
    resent: int = 0
    resend_passes: int = 0
    acks: int = 0
    dropped: int = 0
    spool_failures: int = 0
    acks_refused: int = 0  # acks not signed by cloud-audit (with a trust bundle): applied to nothing
    checkpoints: int = 0


@dataclass(frozen=True)
class ChainHead:
    """The last record of the chain, as a checkpoint names it."""

    seq: int
    hash: str
    run_id: str | None  # the run the record belongs to (None: not known after a restart)


class AuditShipper:
    """Spool, publish, acknowledge and resend the audit records of one MEC (thread-safe `ship`)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        mec_id: str,
        spool: AuditSpool,
        publisher: zenoh.Publisher,
        resend_interval_s: float = 2.0,
        resend_rate_per_s: float = 2000.0,
        signer: Signer | None = None,
        verifier: Verifier | None = None,
        checkpoint_every: int = 100,
        checkpoint_interval_s: float = 5.0,
    ) -> None:
        self.session = session
        self.keys = keys
        self.mec_id = mec_id
        self.spool = spool
        self.publisher = publisher
        self.resend_interval_s = resend_interval_s
        self.resend_rate_per_s = resend_rate_per_s
        self.stats = ShipperStats()
        self._events: queue.Queue[Any] = queue.Queue()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._work, name="audit-spool")
        self._declared: list[Any] = []
        self._clouds: set[str] = set()  # liveliness keys of the cloud-audit instances alive now
        self._again = False  # a reconnect came during a resend pass: do another full pass after it
        # With a signer every record goes out in its envelope and checkpoints are published; with a verifier
        # only acks signed by cloud-audit drop anything from the spool (a forged ack drops nothing).
        self.signer = signer
        self.verifier = verifier
        self.checkpoint_every = checkpoint_every
        self.checkpoint_interval_s = checkpoint_interval_s
        self._head: ChainHead | None = None  # the last record shipped (or, after a restart, recovered)
        self._checkpointed_seq = -1
        self._last_checkpoint = time.monotonic()
        self._checkpoint_lock = threading.Lock()
        self._checkpoints: dict[str | None, bytes] = {}  # run id -> its latest checkpoint (republished)
        self._finals: dict[str | None, None] = {}  # runs whose final checkpoint was published (the latest few)

    # --- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the spool thread, then subscribe to acks and to cloud-audit's liveliness (with history)."""
        self._thread.start()
        self._declared = [
            bus.subscribe(self.session, self.keys.audit_ack(self.mec_id), AckMessage, self._on_ack),
            bus.subscribe(self.session, self.keys.run_result_all(), RunResult, self._on_result),
            self.session.liveliness().declare_subscriber(
                self.keys.alive_all(CLOUD_SERVICE), self._on_cloud_liveliness, history=True
            ),
        ]
        pending = self.spool.count()
        if pending:
            log.info("audit spool holds %d unacknowledged record(s) from before", pending)

    def close(self) -> None:
        """Publish the final checkpoint, stop listening, stop the spool thread (a resend ends at its next record)."""
        self.checkpoint(final=True)
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared = []
        self._stopping.set()
        self._events.put(_STOP)
        if self._thread.is_alive():
            self._thread.join(timeout=10.0)

    # --- the worker's side ---------------------------------------------------------------------

    def ship(self, records: list[AuditRecord], bodies: list[bytes] | None = None) -> None:
        """Commit the records to the spool, then publish them (BLOCK), in order. Never raises.

        `bodies`: the records already encoded (any JSON of the record; the arbiter gives their stored form).
        """
        if records:
            self.send(records, self.commit(records, bodies))

    def commit(
        self, records: list[AuditRecord], bodies: list[bytes] | None = None,
        envelopes: Mapping[int, Envelope] | None = None,
    ) -> list[bytes]:
        """Sign the records (those without an envelope in `envelopes`, by seq) and commit them to the spool
        (synced), not published yet; the bytes `send` takes. Never raises.
        """
        if not records:
            return []
        if bodies is None:
            bodies = [encode(r) for r in records]
        bodies = signed_bodies(self.signer, records, bodies, envelopes)
        try:
            self.spool.put(records, bodies)
        except Exception:  # still published: the cloud may store them; only the resend guarantee is lost
            self.stats.spool_failures += 1
            log.exception("could not spool audit records %d..%d", records[0].seq, records[-1].seq)
        return bodies

    def send(self, records: list[AuditRecord], bodies: list[bytes]) -> None:
        """Publish committed records (BLOCK), in order, and checkpoint when due. Never raises."""
        if not records:
            return
        sent: list[int] = []
        for record, body in zip(records, bodies, strict=True):
            try:
                self.publisher.put(body)
                sent.append(record.seq)
            except Exception:  # spooled: a resend will deliver it
                log.exception("could not publish audit record %s", record.record_id)
        self.spool.mark_sent(sent)
        self.stats.published += len(sent)
        with self._checkpoint_lock:
            last = records[-1]
            self._head = ChainHead(last.seq, last.hash, last.run_id)
            due = self._head.seq - self._checkpointed_seq >= self.checkpoint_every
        if due:
            self.checkpoint()

    # --- checkpoints -----------------------------------------------------------------------------

    def resume(self, head: ChainHead) -> None:
        """The chain's head as a restarted arbiter recovered it: checkpoints (a run's final one) cover it
        even when the run decides nothing more after the restart."""
        with self._checkpoint_lock:
            if self._head is None:
                self._head = head

    def checkpoint(self, final: bool = False, run_id: str | None = None) -> bool:
        """Publish the signed head of the chain (if something was shipped since, or `final`); True if published.

        With `run_id`, only when the head belongs to that run (the run's final checkpoint at its result).
        """
        if self.signer is None:
            return False
        with self._checkpoint_lock:
            head = self._head
            if head is None or (run_id is not None and head.run_id != run_id):
                return False
            if head.seq == self._checkpointed_seq and not final:
                return False
            cp = AuditCheckpoint(mec_id=self.mec_id, seq=head.seq, head_hash=head.hash, count=head.seq + 1,
                                 run_id=head.run_id, final=final, wall_time_unix_s=time.time())
            signed = SignedCheckpoint(envelope=self.signer.sign("audit-checkpoint", message_digest(cp)), checkpoint=cp)
            body = encode(signed)
            self._checkpointed_seq = head.seq
            self._last_checkpoint = time.monotonic()
            self._checkpoints[head.run_id] = body
            while len(self._checkpoints) > CHECKPOINTS_KEPT:
                self._checkpoints.pop(next(iter(self._checkpoints)))
            if final:
                self._finals[head.run_id] = None
                while len(self._finals) > CHECKPOINTS_KEPT:
                    self._finals.pop(next(iter(self._finals)))
        try:
            self.session.put(self.keys.audit_checkpoint(self.mec_id), body,
                             congestion_control=zenoh.CongestionControl.BLOCK)
        except Exception:  # republished when cloud-audit reappears
            log.exception("could not publish the checkpoint at seq %d", cp.seq)
            return False
        self.stats.checkpoints += 1
        return True

    def run_started(self, run_id: str) -> bool:
        """A new run started: the run the chain's head belongs to is over for this MEC. Its final checkpoint is
        published now unless it was at that run's result, which a restarted arbiter can miss (the run ended
        while it was down). True if published."""
        with self._checkpoint_lock:
            previous = self._head.run_id if self._head is not None else None
            done = previous in self._finals
        if previous is None or previous == run_id or done:
            return False
        return self.checkpoint(final=True, run_id=previous)

    def _republish_checkpoints(self) -> None:
        with self._checkpoint_lock:
            bodies = list(self._checkpoints.values())
        for body in bodies:
            try:
                self.session.put(self.keys.audit_checkpoint(self.mec_id), body,
                                 congestion_control=zenoh.CongestionControl.BLOCK)
            except Exception:
                log.exception("could not republish a checkpoint")
                return

    def _on_result(self, result: RunResult, _key: str) -> None:
        self._events.put(result)

    # --- zenoh callbacks: enqueue only ---------------------------------------------------------

    def _on_ack(self, message: SignedAuditAck | AuditAck, _key: str) -> None:
        ack = self._trusted(message)
        if ack is not None:
            self._events.put(ack)

    def _trusted(self, message: SignedAuditAck | AuditAck | None) -> AuditAck | None:
        """The ack, if it may drop records: with a verifier only one signed by cloud-audit (a forgery drops nothing)."""
        if message is None:
            return None
        if self.verifier is None:
            return message.ack if isinstance(message, SignedAuditAck) else message
        if not isinstance(message, SignedAuditAck):
            self.verifier.fail(Reason.UNSIGNED, "?", "audit-ack")
            self.stats.acks_refused += 1
            return None
        if not self.verifier.verify("audit-ack", message_digest(message.ack), message.envelope):
            self.stats.acks_refused += 1
            return None
        return message.ack

    def _on_cloud_liveliness(self, sample: zenoh.Sample) -> None:
        self._events.put(_Cloud(sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr)))

    # --- spool thread --------------------------------------------------------------------------

    def _work(self) -> None:
        next_periodic = time.monotonic() + self.resend_interval_s
        while True:
            try:
                event = self._events.get(timeout=max(0.0, next_periodic - time.monotonic()))
            except queue.Empty:
                event = None
            try:
                if event is _STOP:
                    return
                if event is None:
                    next_periodic = time.monotonic() + self.resend_interval_s
                    if time.monotonic() - self._last_checkpoint >= self.checkpoint_interval_s:
                        self.checkpoint()
                    if self._clouds:
                        self._again = False
                        self._resend(sent_before=time.monotonic() - self.resend_interval_s, why="periodic")
                        if self._again and not self._stopping.is_set():
                            self._reconnected()  # a cloud (re)appeared during the pass
                elif self._handle(event) and not self._stopping.is_set():
                    self._reconnected()
            except Exception:  # the next event or period tries again
                log.exception("audit spool thread failed on %s", type(event).__name__)

    def _handle(self, event: Any) -> bool:
        """Apply an ack or a liveliness change; True when a cloud-audit instance (re)appeared."""
        if isinstance(event, AuditAck):
            self._apply(event)
        elif isinstance(event, RunResult):
            self.checkpoint(final=True, run_id=event.run_id)
        elif isinstance(event, _Cloud):
            if event.alive:
                log.info("cloud-audit %s is alive: resending what it has not acknowledged", last_chunk(event.key))
                self._clouds.add(event.key)
                return True
            self._clouds.discard(event.key)
            log.info("cloud-audit %s is gone: records stay spooled until it is back", last_chunk(event.key))
        return False

    def _reconnected(self) -> None:
        # Ask first (the cloud answers `get` on audit-ack/<mec_id>): what it already stored is not resent.
        try:
            ack = self._trusted(
                bus.query(self.session, self.keys.audit_ack(self.mec_id), None, AckMessage, ACK_QUERY_TIMEOUT_S)
            )
        except bus.QueryError as exc:
            log.warning("the cloud refused the ack query: %s", exc)
            ack = None
        if ack is not None:
            self._apply(ack)
        self._republish_checkpoints()
        while True:
            self._again = False
            if not self._resend(sent_before=None, why="reconnect") or not self._again:
                return

    def _apply(self, ack: AuditAck) -> None:
        if ack.mec_id != self.mec_id:
            return
        self.stats.acks += 1
        result = self.spool.acknowledge(ack)
        self.stats.dropped += result.dropped
        if result.fork_at is not None:
            log.error(
                "the cloud stores a different record at seq %d than this arbiter wrote: the chains have forked",
                result.fork_at,
            )
        if result.conflicts:
            log.error(
                "the cloud refused conflicting copies of seq %s; kept aside in the spool's conflicts table",
                ", ".join(map(str, result.conflicts)),
            )
        if result.dropped:
            log.debug("ack through seq %s: %d record(s) dropped from the spool", ack.highest_seq, result.dropped)

    def _resend(self, sent_before: float | None, why: str) -> bool:
        """Republish spooled records in seq order at the bounded rate; False if stopped or the cloud went away."""
        cursor = -1
        started = time.monotonic()
        count = 0
        while not self._stopping.is_set():
            if not self._drain():
                return False
            batch = self.spool.pending(after_seq=cursor, limit=CHUNK, sent_before=sent_before)
            if not batch:
                break
            for item in batch:
                # bounded rate: the n-th record not before started + n / rate
                delay = started + count / self.resend_rate_per_s - time.monotonic()
                if delay > 0 and self._stopping.wait(delay):
                    return False
                try:
                    self.publisher.put(item.body)
                except Exception:
                    log.exception("could not resend audit record seq %d", item.seq)
                    return False
                count += 1
            self.spool.mark_sent([item.seq for item in batch])
            cursor = batch[-1].seq
        if count:
            self.stats.resent += count
            self.stats.resend_passes += 1
            log.info("resent %d unacknowledged audit record(s) (%s)", count, why)
        return not self._stopping.is_set()

    def _drain(self) -> bool:
        """Apply the events that came during a resend; False to stop the pass (stopping, or no cloud left)."""
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return bool(self._clouds)
            if event is _STOP:
                self._events.put(_STOP)
                return False
            if self._handle(event):
                self._again = True
