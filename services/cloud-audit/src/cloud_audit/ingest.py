"""Zenoh adapter of the ingest: subscribes to audit records and run manifests and hands them to the writer."""

from __future__ import annotations

import logging

import zenoh
from mindcavs_proto import AuditRecord, Keys, RunManifest, last_chunk
from mindcavs_proto.bus import subscribe

from .writer import AuditWriter, WriterStats

log = logging.getLogger(__name__)


class Ingest:
    """Feeds `Keys(region).audit_all()` and `manifest_all()` into an AuditWriter until stopped."""

    def __init__(self, session: zenoh.Session, keys: Keys, writer: AuditWriter) -> None:
        self.session = session
        self.keys = keys
        self.writer = writer
        self._subscribers: list[zenoh.Subscriber] = []

    def start(self) -> None:
        """Start the writer, then declare the subscribers (so nothing received can find it not running)."""
        self.writer.start()
        self._subscribers = [
            subscribe(self.session, self.keys.audit_all(), AuditRecord, self._on_record),
            subscribe(self.session, self.keys.manifest_all(), RunManifest, self._on_manifest),
        ]
        log.info("ingesting %s and %s", self.keys.audit_all(), self.keys.manifest_all())

    def stop(self, timeout_s: float = 30.0) -> WriterStats:
        """Undeclare the subscribers first (no new input), then write everything received; returns the counters."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        self.writer.stop(timeout_s)
        return self.writer.stats

    def _on_record(self, record: AuditRecord, key: str) -> None:
        if last_chunk(key) != record.mec_id:
            # Stored anyway (it is evidence), but a record on another MEC's key deserves a trace.
            log.warning("record %s claims mec_id %r but came on %s", record.record_id, record.mec_id, key)
        self.writer.submit(record)

    def _on_manifest(self, manifest: RunManifest, key: str) -> None:
        if last_chunk(key) != manifest.run_id:
            log.warning("manifest of run %r came on %s", manifest.run_id, key)
        self.writer.submit(manifest)
