"""Zenoh adapter of the ingest: subscribes to records, manifests, results and telemetry; acknowledges what is stored."""

from __future__ import annotations

import logging
import threading
import time

import zenoh
from mindcavs_proto import (
    AuditAck,
    AuditRecord,
    Keys,
    RunManifest,
    RunResult,
    SeqRange,
    SignedAuditAck,
    SignedAuditRecord,
    SignedCheckpoint,
    TelemetryFrame,
    last_chunk,
)
from mindcavs_proto.bus import publish, subscribe
from mindcavs_proto.codec import DecodeError, encode
from mindcavs_proto.security import Identity, Signer, message_digest

from .domain.chain import ChainMonitor
from .domain.wire import ReceivedRecord, decode_record_message
from .store import AuditStore, TelemetryItem
from .writer import AuditWriter, WriterStats

log = logging.getLogger(__name__)


class Acknowledger:
    """Builds a MEC's AuditAck from the chain monitor (memory) and the stored hash of its gap-free prefix."""

    def __init__(self, store: AuditStore, monitor: ChainMonitor) -> None:
        self.store = store
        self.monitor = monitor
        self._lock = threading.Lock()
        self._hashes: dict[str, tuple[int, str | None]] = {}  # mec_id -> (stored_through_seq, its hash)

    def ack(self, mec_id: str) -> AuditAck:
        """The current acknowledgement of one MEC's chain (empty if nothing of it is stored)."""
        state = self.monitor.state(mec_id)
        through = state.stored_through_seq
        with self._lock:
            cached = self._hashes.get(mec_id)
        if through < 0:
            through_hash = None
        elif cached is not None and cached[0] == through:
            through_hash = cached[1]
        else:
            through_hash = self.store.record_hash(mec_id, through)
            with self._lock:
                self._hashes[mec_id] = (through, through_hash)
        return AuditAck(
            mec_id=mec_id,
            stored_through_seq=through,
            stored_through_hash=through_hash,
            highest_seq=state.highest_seq,
            missing=tuple(SeqRange(first=a, last=b) for a, b in state.missing),
            missing_truncated=state.missing_truncated,
            conflicts=state.conflicts,
            records=state.records,
            wall_time_unix_s=time.time(),
        )


class Ingest:
    """Feeds the region's audit, manifest, result and telemetry keys into an AuditWriter until stopped.

    After every commit it publishes an AuditAck on `audit-ack/<mec_id>` for each MEC the commit touched, and
    every `ack_interval_s` for every MEC it knows; it also answers `get` on `audit-ack/<mec_id>` (or
    `audit-ack/*`: one reply per MEC), so an arbiter can ask what is stored the moment it reconnects.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        writer: AuditWriter,
        ack_interval_s: float = 1.0,
        signer: Signer | None = None,
        identity: Identity | None = None,
    ) -> None:
        self.session = session
        # Signs every ack (an arbiter with a trust bundle drops spooled records on none other) and admits
        # manifests, results and telemetry only when the conductor signed them.
        self.identity = identity if identity is not None else Identity(signer, None)
        self.signer = self.identity.signer
        self.keys = keys
        self.writer = writer
        self.monitor = writer.monitor
        self.ack_interval_s = ack_interval_s
        self.acks = Acknowledger(writer.store, writer.monitor)
        self._declared: list[zenoh.Subscriber | zenoh.Queryable] = []
        self._dirty: set[str] = set()
        self._wake = threading.Condition()
        self._stopping = False
        self._ack_thread: threading.Thread | None = None
        self.acks_published = 0
        writer.on_stored = self._on_stored

    def start(self) -> None:
        """Start the writer, then declare the subscribers and the ack queryable, then the ack publisher."""
        self.writer.start()
        self._stopping = False
        self._declared = [
            self.session.declare_subscriber(self.keys.audit_all(), self._on_record_sample),
            subscribe(self.session, self.keys.audit_checkpoint_all(), SignedCheckpoint, self._on_checkpoint),
            subscribe(self.session, self.keys.manifest_all(), RunManifest, self._on_manifest,
                      identity=self.identity, kind="manifest"),
            subscribe(self.session, self.keys.run_result_all(), RunResult, self._on_result,
                      identity=self.identity, kind="run-result"),
            subscribe(self.session, self.keys.telemetry(), TelemetryFrame, self._on_frame,
                      identity=self.identity, kind="telemetry"),
            self.session.declare_queryable(self.keys.audit_ack_all(), self._on_ack_query),
        ]
        # Not a daemon: stop() ends it; a daemon could be killed halfway through a put at interpreter exit.
        self._ack_thread = threading.Thread(target=self._ack_loop, name="audit-ack")
        self._ack_thread.start()
        log.info(
            "ingesting %s, %s, %s, %s; acknowledging on %s",
            self.keys.audit_all(),
            self.keys.manifest_all(),
            self.keys.run_result_all(),
            self.keys.telemetry(),
            self.keys.audit_ack_all(),
        )

    def stop(self, timeout_s: float = 30.0) -> WriterStats:
        """Undeclare everything (no new input), write everything received, publish last acks; returns counters."""
        for declared in self._declared:
            declared.undeclare()
        self._declared = []
        self.writer.stop(timeout_s)
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        if self._ack_thread is not None:
            self._ack_thread.join(timeout_s)
            self._ack_thread = None
        return self.writer.stats

    # --- Zenoh callbacks: decode and queue only ----------------------------------------------------------

    def _on_record_sample(self, sample: zenoh.Sample) -> None:
        """A signed record (what arbiters publish) or, from before signatures, a bare one; bad payloads logged."""
        raw = sample.payload.to_bytes()
        key = str(sample.key_expr)
        try:
            item = decode_record_message(raw, unparsed_ok=self.writer.verifier is not None)
        except DecodeError as exc:
            log.warning("dropping bad message on %s: %s", key, exc)
            return
        try:
            self._on_record(item, key)
        except Exception:  # a handler bug must not kill the zenoh callback thread silently
            log.exception("handler failed for message on %s", key)

    def _on_record(self, item: SignedAuditRecord | ReceivedRecord | AuditRecord, key: str) -> None:
        record = item if isinstance(item, AuditRecord) else item.record
        if last_chunk(key) != record.mec_id:
            # Judged on its own (a record on another MEC's key deserves a trace): the signature decides.
            log.warning("record %s claims mec_id %r but came on %s", record.record_id, record.mec_id, key)
        self.writer.submit(item)

    def _on_checkpoint(self, signed: SignedCheckpoint, key: str) -> None:
        if last_chunk(key) != signed.checkpoint.mec_id:
            log.warning("checkpoint of %r came on %s", signed.checkpoint.mec_id, key)
        self.writer.submit(signed)

    def signed_ack(self, mec_id: str) -> AuditAck | SignedAuditAck:
        """The current ack of a MEC's chain, in its envelope when this service has a key."""
        ack = self.acks.ack(mec_id)
        if self.signer is None:
            return ack
        return SignedAuditAck(envelope=self.signer.sign("audit-ack", message_digest(ack)), ack=ack)

    def _on_manifest(self, manifest: RunManifest, key: str) -> None:
        if last_chunk(key) != manifest.run_id:
            log.warning("manifest of run %r came on %s", manifest.run_id, key)
        self.writer.submit(manifest)

    def _on_result(self, result: RunResult, key: str) -> None:
        if last_chunk(key) != result.run_id:
            log.warning("result of run %r came on %s", result.run_id, key)
        self.writer.submit(result)

    def _on_frame(self, frame: TelemetryFrame, key: str) -> None:
        # The frame carries no run id: the key's last chunk is the run (Keys.telemetry(run_id)).
        self.writer.submit(TelemetryItem(last_chunk(key), frame))

    def _on_ack_query(self, query: zenoh.Query) -> None:
        try:
            wanted = last_chunk(query.key_expr)
            mec_ids = self.monitor.mec_ids() if "*" in wanted else [wanted]
            for mec_id in mec_ids:
                query.reply(self.keys.audit_ack(mec_id), encode(self.signed_ack(mec_id)))
        except Exception:  # a failed answer is a timeout for the asker, never a dead zenoh thread
            log.exception("could not answer the ack query on %s", query.key_expr)
        finally:
            query.drop()

    # --- acknowledgements ---------------------------------------------------------------------------------

    def _on_stored(self, mec_ids: set[str]) -> None:
        with self._wake:
            self._dirty |= mec_ids
            self._wake.notify_all()

    def _ack_loop(self) -> None:
        next_all = time.monotonic() + self.ack_interval_s
        while True:
            with self._wake:
                while not self._dirty and not self._stopping and time.monotonic() < next_all:
                    self._wake.wait(max(0.0, next_all - time.monotonic()))
                stopping = self._stopping
                dirty, self._dirty = self._dirty, set()
            if stopping or time.monotonic() >= next_all:
                dirty |= set(self.monitor.mec_ids())
                next_all = time.monotonic() + self.ack_interval_s
            for mec_id in sorted(dirty):
                self._publish_ack(mec_id)
            if stopping:
                return

    def _publish_ack(self, mec_id: str) -> None:
        try:
            publish(self.session, self.keys.audit_ack(mec_id), self.signed_ack(mec_id))
            self.acks_published += 1
        except Exception:  # the next period repeats it
            log.exception("could not publish the ack of %s", mec_id)
