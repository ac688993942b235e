"""The Zenoh ingest in process on a real router: what is published is stored, and acks say what is stored."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh
from cloud_audit.ingest import Ingest
from cloud_audit.samples import sample_frames, sample_manifest, sample_records, sample_result
from cloud_audit.store import AuditStore
from cloud_audit.writer import AuditWriter
from mindcavs_proto import AuditAck, Keys, SeqRange
from mindcavs_proto.bus import open_session, publish, query, subscribe
from mindcavs_proto.settings import ZenohSettings


def wait_for(condition, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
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
        try:
            time.sleep(0.3)  # let the router learn the new subscribers before anything is published
            zenoh_session.put(keys.audit("mec-7"), b'{"not": "a record"}')
            publish(zenoh_session, keys.manifest("run-z"), sample_manifest("run-z"))
            for record in records:  # as the arbiter publishes them (BLOCK): a loaded machine drops nothing
                publish(zenoh_session, keys.audit(record.mec_id), record, block=True)
            assert wait_for(lambda: writer.stats.received == 121), writer.stats
        finally:  # a failure must not leave the writer's thread running (pytest would never exit)
            stats = ingest.stop()

        assert (stats.inserted, stats.runs, stats.failed) == (120, 1, 0)
        assert store.records("run-z") == records  # the last partial batch was flushed by stop()
        publish(zenoh_session, keys.audit("mec-7"), sample_records("run-z", 1, start_seq=500)[0])
        time.sleep(0.3)
        assert writer.stats.received == 121 and writer.stats.dropped == 0  # undeclared: nothing more arrives


def test_telemetry_frames_take_the_run_id_of_their_key_and_results_become_metrics(
    tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings
) -> None:
    keys = Keys(zenoh_settings.region)
    frames = sample_frames("run-t", 25)
    with AuditStore(f"sqlite:///{tmp_path / 'audit.sqlite'}") as store, open_session(zenoh_settings) as session:
        ingest = Ingest(session, keys, AuditWriter(store, batch_size=100, flush_interval_s=0.05))
        ingest.start()
        time.sleep(0.3)
        for frame in frames:
            zenoh_session.put(keys.telemetry("run-t"), frame.model_dump_json(exclude_none=True),
                              congestion_control=zenoh.CongestionControl.BLOCK)
        publish(zenoh_session, keys.run_result("run-t"), sample_result("run-t"))
        assert wait_for(lambda: ingest.writer.stats.received == 26), ingest.writer.stats
        ingest.stop()

        assert store.telemetry_page("run-t") == (25, frames)
        run = store.get_run("run-t")
        assert run is not None and run.metrics == sample_result("run-t") and run.telemetry_frames == 25


def test_acks_are_published_after_commits_and_answered_on_query(
    tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings
) -> None:
    keys = Keys(zenoh_settings.region)
    records = sample_records("run-a", 10, mec_id="mec-7")
    acks: list[AuditAck] = []
    lock = threading.Lock()

    def on_ack(ack: AuditAck, _key: str) -> None:
        with lock:
            acks.append(ack)

    def latest(predicate) -> AuditAck | None:
        with lock:
            return next((a for a in reversed(acks) if predicate(a)), None)

    listener = subscribe(zenoh_session, keys.audit_ack("mec-7"), AuditAck, on_ack)
    try:
        with AuditStore(f"sqlite:///{tmp_path / 'audit.sqlite'}") as store, open_session(zenoh_settings) as session:
            ingest = Ingest(
                session, keys, AuditWriter(store, batch_size=100, flush_interval_s=0.05), ack_interval_s=0.2
            )
            ingest.start()
            time.sleep(0.3)
            for record in records:
                if record.seq != 4:
                    publish(zenoh_session, keys.audit("mec-7"), record)

            ack = wait_for(lambda: latest(lambda a: a.highest_seq == 9))
            assert ack is not None, acks
            assert (ack.stored_through_seq, ack.stored_through_hash) == (3, records[3].hash)
            assert (ack.missing, ack.records, ack.conflicts) == ((SeqRange(first=4, last=4),), 9, ())

            answered = query(zenoh_session, keys.audit_ack("mec-7"), None, AuditAck, 2.0)
            assert answered is not None and answered.missing == ack.missing
            unknown = query(zenoh_session, keys.audit_ack("mec-nobody"), None, AuditAck, 2.0)
            assert unknown is not None and (unknown.records, unknown.stored_through_seq) == (0, -1)

            publish(zenoh_session, keys.audit("mec-7"), records[4])  # the resend fills the gap
            publish(zenoh_session, keys.audit("mec-8"), sample_records("run-a", 1, mec_id="mec-8")[0])
            done = wait_for(lambda: latest(lambda a: a.stored_through_seq == 9))
            assert done is not None and done.missing == () and done.stored_through_hash == records[9].hash

            every = [
                r.ok.payload.to_bytes()
                for r in zenoh_session.get(keys.audit_ack_all(), timeout=2.0)
                if r.ok is not None
            ]
            assert sorted(AuditAck.model_validate_json(b).mec_id for b in every) == ["mec-7", "mec-8"]

            count = ingest.acks_published
            assert wait_for(lambda: ingest.acks_published >= count + 4)  # re-published periodically, nothing new
            ingest.stop()
    finally:
        listener.undeclare()
