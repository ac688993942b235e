"""The Zenoh ingest in process, on a real router: what is published on the audit keys ends up in the store."""

from __future__ import annotations

import time
from pathlib import Path

from cloud_audit.ingest import Ingest
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import AuditStore
from cloud_audit.writer import AuditWriter
from mindcavs_proto import Keys
from mindcavs_proto.bus import open_session, publish
from mindcavs_proto.settings import ZenohSettings


def wait_for(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def test_ingest_stores_records_and_manifests_skips_bad_payloads_and_stops_listening(
    tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings
) -> None:
    keys = Keys(zenoh_settings.region)
    records = sample_records("run-z", 120, mec_id="mec-7")
    with AuditStore(f"sqlite:///{tmp_path / 'audit.sqlite'}") as store, open_session(zenoh_settings) as session:
        writer = AuditWriter(store, batch_size=50, flush_interval_s=5.0)  # only size or stop() flushes in time
        ingest = Ingest(session, keys, writer)
        ingest.start()
        time.sleep(0.3)  # let the router learn the new subscribers before anything is published
        zenoh_session.put(keys.audit("mec-7"), b'{"not": "a record"}')
        publish(zenoh_session, keys.manifest("run-z"), sample_manifest("run-z"))
        for record in records:
            publish(zenoh_session, keys.audit(record.mec_id), record)
        assert wait_for(lambda: writer.stats.received == 121), writer.stats

        stats = ingest.stop()

        assert (stats.inserted, stats.runs, stats.failed) == (120, 1, 0)
        assert store.records("run-z") == records  # the last partial batch was flushed by stop()
        publish(zenoh_session, keys.audit("mec-7"), sample_records("run-z", 1, start_seq=500)[0])
        time.sleep(0.3)
        assert writer.stats.received == 121 and writer.stats.dropped == 0  # undeclared: nothing more arrives
