"""Unit tests of the batching writer on a real SQLite store (no Zenoh)."""

from __future__ import annotations

import threading
import time

import pytest
from cloud_audit import writer as writer_module
from cloud_audit.domain.chain import ChainMonitor
from cloud_audit.samples import sample_frames, sample_manifest, sample_records, sample_result
from cloud_audit.store import AuditStore, Batch, BatchResult, StoreError
from cloud_audit.writer import AuditWriter


def wait_for(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_stop_flushes_everything_accepted_even_before_the_interval(store: AuditStore) -> None:
    writer = AuditWriter(store, batch_size=100, flush_interval_s=60.0)  # only size or stop() flush
    writer.start()
    records = sample_records("run-1", 250)
    writer.submit(sample_manifest("run-1"))
    for r in records:
        assert writer.submit(r)

    assert writer.stop(timeout_s=10)

    assert store.records("run-1") == records
    assert store.get_run("run-1").manifest is not None
    stats = writer.stats
    assert (stats.received, stats.inserted, stats.runs, stats.dropped, stats.failed) == (251, 250, 1, 0, 0)
    assert stats.batches == 3  # 251 items in batches of at most 100, all written by stop()


def test_records_are_written_after_the_flush_interval_without_stopping(store: AuditStore) -> None:
    writer = AuditWriter(store, batch_size=1000, flush_interval_s=0.05)
    writer.start()
    try:
        writer.submit(sample_records("run-1", 1)[0])
        assert wait_for(lambda: store.count_records() == 1, timeout_s=2.0)
    finally:
        writer.stop()


def test_full_batches_are_written_in_batch_size_transactions(store: AuditStore) -> None:
    batches: list[int] = []
    real_write = store.write

    def counting_write(batch: Batch) -> BatchResult:
        batches.append(len(batch.records))
        return real_write(batch)

    store.write = counting_write  # type: ignore[method-assign]
    writer = AuditWriter(store, batch_size=40, flush_interval_s=60.0)
    writer.start()
    for r in sample_records("run-1", 100):
        writer.submit(r)
    writer.stop()

    assert sum(batches) == 100 and max(batches) == 40 and batches[:2] == [40, 40]
    assert writer.stats.batches == len(batches)


def test_duplicates_are_counted_not_fatal(store: AuditStore) -> None:
    records = sample_records("run-1", 5)
    writer = AuditWriter(store, batch_size=3, flush_interval_s=0.01)
    writer.start()
    for r in records + records:
        writer.submit(r)
    writer.stop()

    assert (writer.stats.inserted, writer.stats.duplicates) == (5, 5)
    assert store.records("run-1") == records


def test_submit_after_stop_is_refused_and_counted(store: AuditStore) -> None:
    writer = AuditWriter(store)
    writer.start()
    writer.stop()

    assert writer.submit(sample_records("run-1", 1)[0]) is False
    assert writer.stats.dropped == 1 and store.count_records() == 0


def test_submissions_from_many_threads_all_land(store: AuditStore) -> None:
    writer = AuditWriter(store, batch_size=50, flush_interval_s=0.02)
    writer.start()
    streams = [sample_records("run-1", 200, mec_id=f"mec-{i}") for i in range(4)]
    threads = [threading.Thread(target=lambda s=s: [writer.submit(r) for r in s]) for s in streams]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    writer.stop()

    assert store.count_records() == 800 and writer.stats.inserted == 800


def test_a_transient_database_error_is_retried_until_it_passes(store: AuditStore, monkeypatch) -> None:
    monkeypatch.setattr(writer_module, "RETRY_INITIAL_S", 0.01)
    failures = {"left": 2}
    real_write = store.write

    def flaky_write(batch: Batch) -> BatchResult:
        if failures["left"]:
            failures["left"] -= 1
            raise StoreError("database is locked", transient=True)
        return real_write(batch)

    store.write = flaky_write  # type: ignore[method-assign]
    writer = AuditWriter(store, batch_size=10, flush_interval_s=0.01)
    writer.start()
    for r in sample_records("run-1", 10):
        writer.submit(r)
    writer.stop()

    assert failures["left"] == 0 and store.count_records() == 10 and writer.stats.failed == 0


def test_a_record_the_database_refuses_for_good_does_not_block_the_others(store: AuditStore) -> None:
    records = sample_records("run-1", 5)
    poison = records[2]
    real_write = store.write

    def picky_write(batch: Batch) -> BatchResult:
        if poison in batch.records:
            raise StoreError("value out of range", transient=False)
        return real_write(batch)

    store.write = picky_write  # type: ignore[method-assign]
    writer = AuditWriter(store, batch_size=100, flush_interval_s=60.0)
    writer.start()
    for r in records:
        writer.submit(r)
    writer.stop()

    assert [r.seq for r in store.records("run-1")] == [0, 1, 3, 4]
    assert writer.stats.failed == 1 and writer.stats.inserted == 4


def test_a_database_down_at_shutdown_gives_up_after_bounded_retries(store: AuditStore, monkeypatch) -> None:
    monkeypatch.setattr(writer_module, "RETRY_INITIAL_S", 0.01)

    def down(_batch: Batch) -> BatchResult:
        raise StoreError("connection refused", transient=True)

    store.write = down  # type: ignore[method-assign]
    writer = AuditWriter(store, batch_size=100, flush_interval_s=60.0)
    writer.start()
    for r in sample_records("run-1", 3):
        writer.submit(r)

    assert writer.stop(timeout_s=5) is True
    assert writer.stats.failed == 3


@pytest.mark.parametrize("batch_size", [1, 7])
def test_any_batch_size_stores_the_whole_stream(store: AuditStore, batch_size: int) -> None:
    records = sample_records("run-1", 20)
    writer = AuditWriter(store, batch_size=batch_size, flush_interval_s=0.01)
    writer.start()
    for r in records:
        writer.submit(r)
    writer.stop()
    assert store.records("run-1") == records


def test_results_and_telemetry_frames_are_written_with_the_records(store: AuditStore) -> None:
    from cloud_audit.store import TelemetryItem

    writer = AuditWriter(store, batch_size=1000, flush_interval_s=60.0)
    writer.start()
    writer.submit(sample_manifest("run-1"))
    for frame in sample_frames("run-1", 30):
        writer.submit(TelemetryItem("run-1", frame))
    writer.submit(sample_result("run-1"))
    writer.submit(sample_result("run-1"))  # a re-publication of the same result is stored once
    for r in sample_records("run-1", 5):
        writer.submit(r)
    writer.stop()

    run = store.get_run("run-1")
    assert run is not None and run.telemetry_frames == 30 and run.metrics == sample_result("run-1")
    assert (writer.stats.frames, writer.stats.results, writer.stats.inserted) == (30, 1, 5)


def test_the_monitor_learns_stored_keys_and_gaps_and_the_callback_names_the_mecs(store: AuditStore, caplog) -> None:
    records = sample_records("run-1", 10)
    monitor = ChainMonitor()
    touched: list[set[str]] = []
    writer = AuditWriter(store, batch_size=3, flush_interval_s=60.0, monitor=monitor, on_stored=touched.append)
    writer.start()
    for r in records[:3] + records[6:]:  # seq 3..5 never arrive
        writer.submit(r)
    writer.stop()

    state = monitor.state("mec-1")
    assert (state.records, state.stored_through_seq, state.highest_seq, state.missing) == (7, 2, 9, ((3, 5),))
    assert touched and set().union(*touched) == {"mec-1"}
    assert "gap in the chain of mec-1: seq 3..5" in caplog.text


def test_a_conflicting_copy_is_counted_logged_and_told_to_the_monitor(store: AuditStore, caplog) -> None:
    original = sample_records("run-1", 2)
    store.append_records(original)
    monitor = ChainMonitor()
    writer = AuditWriter(store, batch_size=10, flush_interval_s=60.0, monitor=monitor)
    writer.start()
    writer.submit(original[1].model_copy(update={"rationale": "rewritten"}))
    writer.stop()

    assert (writer.stats.conflicts, writer.stats.issues) == (1, 1)
    assert monitor.state("mec-1").conflicts == (1,)
    assert "chain issue conflict at mec-1/1" in caplog.text


def test_a_forged_copy_in_the_same_batch_never_replaces_the_first_body(store: AuditStore) -> None:
    # A second record under the same id and (mec_id, seq) arriving in the same write batch is a conflict; the
    # body stored must stay the one of the record whose chain link was checked (the first), never the forgery's.
    real = sample_records("run-1", 3)
    forged = real[2].model_copy(update={"rationale": "forged: approved"})
    writer = AuditWriter(store, batch_size=100, flush_interval_s=60.0)  # all four items in one batch
    writer.start()
    for r in [*real, forged]:
        writer.submit(r)
    writer.stop()

    assert store.records("run-1") == real
    assert writer.stats.conflicts == 1
