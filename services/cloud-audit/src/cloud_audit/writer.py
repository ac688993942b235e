"""Batching writer: one thread drains a queue of records, manifests, results and frames into the store (no Zenoh)."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from mindcavs_proto import AuditRecord, RunManifest, RunResult, SignedAuditRecord, SignedCheckpoint
from mindcavs_proto.security import Certificate, Envelope, Reason, Verifier, message_digest

from .domain.chain import ChainMonitor
from .domain.trust import Offered, Refused, authenticate
from .domain.wire import ReceivedRecord, RecordHead
from .store import AuditStore, Batch, BatchResult, StoreError, TelemetryItem, canonical_json

log = logging.getLogger(__name__)

MAX_PENDING = 100_000  # items queued before new ones are dropped: callbacks run on Zenoh threads and must not block
RETRY_INITIAL_S = 0.2  # [s] first back-off after a transient database error
RETRY_MAX_S = 5.0  # [s] longest back-off
STOP_RETRIES = 3  # transient failures tolerated per batch once stopping, before the batch is given up

Item = AuditRecord | SignedAuditRecord | ReceivedRecord | SignedCheckpoint | RunManifest | RunResult | TelemetryItem
_STOP = object()


@dataclass(frozen=True)
class _Encoded:
    """A record with its canonical body, encoded by the submitting thread: while the writer thread waits on
    the database, the next records are being encoded (~50 µs each), instead of after it."""

    record: AuditRecord | RecordHead
    body: str
    envelope: Envelope | None = None
    hashed: bool = False  # the body is known to hash to the record's hash


@dataclass(frozen=True)
class WriterStats:
    """Counters of one writer since it started."""

    received: int = 0  # items accepted into the queue
    inserted: int = 0  # records newly stored
    duplicates: int = 0  # records already stored (skipped)
    conflicts: int = 0  # duplicates whose content differs from the stored record
    issues: int = 0  # chain issues detected on ingest (bad hash, broken link, conflict)
    runs: int = 0  # manifests newly stored
    results: int = 0  # run results newly stored
    frames: int = 0  # telemetry frames newly stored
    batches: int = 0  # transactions that stored records
    dropped: int = 0  # items refused because the queue was full or the writer stopped
    failed: int = 0  # items the database refused for good, or given up at shutdown
    quarantined: int = 0  # records and checkpoints refused as not authentic (kept apart, never in a chain)
    checkpoints: int = 0  # signed checkpoints accepted


class AuditWriter:
    """Accepts items from any thread and writes them in batches (one transaction each) on its own thread.

    A batch is written when it holds `batch_size` items or its oldest item has waited `flush_interval_s`.
    `stop()` writes everything accepted before it, then returns. After each commit the chain monitor learns
    the stored keys and `on_stored(mec_ids)` is called (the ingest publishes acknowledgements from it).
    """

    def __init__(
        self,
        store: AuditStore,
        batch_size: int = 500,
        flush_interval_s: float = 0.2,
        monitor: ChainMonitor | None = None,
        on_stored: Callable[[set[str]], None] | None = None,
        verifier: Verifier | None = None,
    ) -> None:
        self.store = store
        # With a verifier only authentic records reach the chain (domain.trust); without one (no trust bundle
        # configured) records are stored as they come, as before signatures existed.
        self.verifier = verifier
        self._certs_stored: set[str] = set()
        self.batch_size = batch_size
        self.flush_interval_s = flush_interval_s
        self.monitor = monitor or ChainMonitor()
        self.on_stored = on_stored
        self._queue: queue.Queue[object] = queue.Queue(maxsize=MAX_PENDING)
        self._lock = threading.Lock()
        # Plain counters, snapshotted on read: building a new WriterStats per received item cost more than
        # storing the item.
        self._counts: dict[str, int] = dict.fromkeys(WriterStats.__dataclass_fields__, 0)
        self._accepting = False
        self._stopping = False
        self._thread: threading.Thread | None = None

    @property
    def stats(self) -> WriterStats:
        """A snapshot of the counters."""
        with self._lock:
            return WriterStats(**self._counts)

    def _count(self, **deltas: int) -> None:
        with self._lock:
            for name, delta in deltas.items():
                self._counts[name] += delta

    def start(self) -> None:
        """Start the writer thread."""
        # Daemon: if the database hangs at shutdown, stop() times out and the process can still exit.
        self._thread = threading.Thread(target=self._run, name="audit-writer", daemon=True)
        self._accepting = True
        self._thread.start()

    def submit(self, item: Item) -> bool:
        """Queue a record or manifest without blocking; False (and counted as dropped) if it cannot be taken."""
        with self._lock:
            accepting = self._accepting
        if not accepting:
            self._count(dropped=1)
            log.warning("writer stopped: dropping %s", _describe(item))
            return False
        if isinstance(item, AuditRecord):
            queued: object = _Encoded(item, canonical_json(item))
        elif isinstance(item, SignedAuditRecord):
            queued = _Encoded(item.record, canonical_json(item.record), item.envelope)
        elif isinstance(item, ReceivedRecord):
            if self.verifier is None:  # its body is stored as received only once its signature vouches for it
                self._count(dropped=1)
                log.error("no trust bundle: refusing %s received unparsed", _describe(item))
                return False
            queued = _Encoded(item.record, item.body, item.envelope, hashed=True)
        else:
            queued = item
        try:
            self._queue.put_nowait(queued)
        except queue.Full:
            self._count(dropped=1)
            log.error("audit queue full (%d items): dropping %s", MAX_PENDING, _describe(item))
            return False
        self._count(received=1)
        return True

    def stop(self, timeout_s: float = 30.0) -> bool:
        """Write everything accepted so far and end the thread; False if it did not finish within `timeout_s`."""
        with self._lock:
            self._accepting = False
        if self._thread is None:
            return True
        deadline = time.monotonic() + timeout_s
        try:
            self._queue.put(_STOP, timeout=timeout_s)  # waits only while the queue is full
        except queue.Full:
            log.error("audit writer is stuck; %d items may be lost", self.pending)
            return False
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("audit writer did not finish within %.1f s; %d items may be lost", timeout_s, self.pending)
            return False
        return True

    @property
    def pending(self) -> int:
        """Items queued but not yet taken by the writer thread."""
        return self._queue.qsize()

    def _run(self) -> None:
        batch = Batch()
        offered: list[Offered] = []
        deadline: float | None = None
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None  # the oldest item has waited flush_interval_s
            if item is _STOP:
                self._stopping = True
                self._flush(self._admit(batch, offered))
                return
            if isinstance(item, _Encoded):
                offered.append(Offered(item.record, item.body, item.envelope, item.hashed))
                batch.records.append(item.record)
            elif isinstance(item, SignedCheckpoint):
                batch.checkpoints.append(item)
            elif isinstance(item, RunManifest):
                batch.manifests.append(item)
            elif isinstance(item, RunResult):
                batch.results.append(item)
            elif isinstance(item, TelemetryItem):
                batch.frames.append(item)
            if item is not None:
                if deadline is None:
                    deadline = time.monotonic() + self.flush_interval_s
                if len(batch) < self.batch_size and time.monotonic() < deadline:
                    continue
            self._flush(self._admit(batch, offered))
            batch, offered, deadline = Batch(), [], None

    def _admit(self, batch: Batch, offered: list[Offered]) -> Batch:
        """Keep the authentic records and checkpoints of a batch; put the others in its quarantine."""
        accepted = offered
        if self.verifier is not None:
            accepted, refused = authenticate(offered, self.verifier)
            batch.quarantine.extend(refused)
            batch.signatures = {(o.record.mec_id, o.record.seq): o.envelope for o in accepted if o.envelope}
            checkpoints = []
            for signed in batch.checkpoints:
                cp = signed.checkpoint
                verdict = self.verifier.verify("audit-checkpoint", message_digest(cp), signed.envelope, cp.mec_id)
                if verdict:
                    checkpoints.append(signed)
                else:
                    batch.quarantine.append(Refused("audit-checkpoint", cp.mec_id, cp.seq, signed.envelope.signer,
                                                    (verdict.reason or Reason.BAD_SIGNATURE).value, verdict.detail,
                                                    signed.model_dump_json()))
            batch.checkpoints = checkpoints
            batch.certificates = self._new_certificates([*(o.envelope for o in accepted if o.envelope),
                                                         *(c.envelope for c in checkpoints)])
            batch.hashes_checked = True  # authenticate() checked that every accepted body hashes to its hash
        batch.records = [o.record for o in accepted]
        # The first copy of a record id wins, as the store keeps the first record: a later copy's body
        # (a conflicting resend) must never be stored under the first one's checked link.
        batch.bodies = {}
        for o in accepted:
            batch.bodies.setdefault(o.record.record_id, o.body)
        return batch  # each refusal was counted and (once per signer and reason) logged by the verifier

    def _new_certificates(self, envelopes: list[Envelope]) -> list[Certificate]:
        """The certificates (and root) that signed what this batch stores, the first time each is seen."""
        assert self.verifier is not None
        found: list[Certificate] = []
        for digest in {e.cert for e in envelopes} - self._certs_stored:
            cert = self.verifier.certificate(digest)
            if cert is not None:
                found.append(cert)
        if found and self.verifier.root_digest not in self._certs_stored:
            found.append(self.verifier.root)
        return found

    def _flush(self, batch: Batch) -> None:
        if not len(batch):
            return
        try:
            self._write_with_retry(batch)
        except Exception as exc:  # not transient: find the items the database refuses, keep the rest
            log.warning("batch of %d items refused (%s); writing them one by one", len(batch), exc)
            extras = Batch(quarantine=batch.quarantine, checkpoints=batch.checkpoints, certificates=batch.certificates)
            try:
                self._write_with_retry(extras)
            except Exception as extras_exc:
                self._count(failed=len(extras))
                log.error("could not store %d checkpoints and quarantined items: %s", len(extras), extras_exc)
            for item in batch.items():
                single = Batch()
                if isinstance(item, AuditRecord | RecordHead):
                    single.records.append(item)
                    single.hashes_checked = batch.hashes_checked
                    single.bodies = batch.bodies
                    single.signatures = batch.signatures
                elif isinstance(item, RunManifest):
                    single.manifests.append(item)
                elif isinstance(item, RunResult):
                    single.results.append(item)
                elif isinstance(item, TelemetryItem):
                    single.frames.append(item)
                try:
                    self._write_with_retry(single)
                except Exception as item_exc:
                    self._count(failed=1)
                    log.error("could not store %s: %s", _describe(item), item_exc)

    def _write_with_retry(self, batch: Batch) -> None:
        delay_s = RETRY_INITIAL_S
        attempt = 0
        while True:
            try:
                self._write(batch)
                return
            except StoreError as exc:
                if not exc.transient:
                    raise
                attempt += 1
                if self._stopping and attempt > STOP_RETRIES:
                    self._count(failed=len(batch))
                    log.error("giving up %d items at shutdown: %s", len(batch), exc)
                    return
                log.warning("database unavailable, retrying in %.1f s: %s", delay_s, exc)
                time.sleep(delay_s)
                delay_s = min(delay_s * 2, RETRY_MAX_S)

    def _write(self, batch: Batch) -> None:
        result: BatchResult = self.store.write(batch)
        records = result.records
        self._certs_stored.update(c.digest for c in batch.certificates)
        self._count(
            quarantined=len(batch.quarantine),
            checkpoints=len(batch.checkpoints),
            runs=result.runs,
            results=result.results,
            frames=result.frames,
            inserted=records.inserted,
            duplicates=records.duplicates,
            conflicts=len(records.conflicts),
            issues=len(records.issues),
            batches=1 if batch.records else 0,
        )
        for issue in records.issues:
            log.warning("chain issue %s at %s/%d: %s", issue.kind, issue.mec_id, issue.seq, issue.detail)
        for mec_id, seq in records.conflicts:
            self.monitor.conflict(mec_id, seq)
        for change in self.monitor.stored(records.stored):
            span = f"{change.first}..{change.last}" if change.last > change.first else str(change.first)
            if change.opened:
                log.warning("gap in the chain of %s: seq %s not received (yet)", change.mec_id, span)
            else:
                log.info("missing seq %s of %s received: gap filled", span, change.mec_id)
        touched = {mec_id for mec_id, _ in records.stored} | {mec_id for mec_id, _ in records.conflicts}
        if touched and self.on_stored is not None:
            try:
                self.on_stored(touched)
            except Exception:  # acknowledging is best effort: the periodic ack repeats it
                log.exception("on_stored callback failed")


def _describe(item: object) -> str:
    if isinstance(item, AuditRecord | RecordHead):
        return f"audit record {item.mec_id}/{item.seq} ({item.record_id})"
    if isinstance(item, SignedAuditRecord | ReceivedRecord):
        return _describe(item.record)
    if isinstance(item, RunManifest):
        return f"manifest of run {item.run_id}"
    if isinstance(item, RunResult):
        return f"result of run {item.run_id}"
    if isinstance(item, TelemetryItem):
        return f"telemetry frame {item.frame.step} of run {item.run_id}"
    return repr(item)
