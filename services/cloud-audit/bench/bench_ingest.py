"""Benchmark of audit ingest into the store (SQLite synchronous FULL vs NORMAL, batch sizes, writer); prints JSON.

Usage: python services/cloud-audit/bench/bench_ingest.py [--records N] [--postgres URL] [--zenoh]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

from cloud_audit import store as store_module
from cloud_audit.samples import sample_records
from cloud_audit.store import AuditStore
from cloud_audit.writer import AuditWriter
from mindcavs_proto import AuditRecord


def _rate(n: int, seconds: float) -> float:
    return round(n / seconds, 1) if seconds > 0 else float("inf")


def bench_append(url: str, records: list[AuditRecord], batch_size: int) -> dict[str, object]:
    """Records per second through append_records, one transaction per `batch_size` records."""
    with AuditStore(url) as store:
        inserted = 0
        t0 = time.perf_counter()
        for i in range(0, len(records), batch_size):
            inserted += store.append_records(records[i : i + batch_size]).inserted
        elapsed = time.perf_counter() - t0
        assert inserted == len(records), "benchmark needs an empty database"
    return {
        "batch_size": batch_size,
        "records": len(records),
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(len(records), elapsed),
    }


def bench_writer(url: str, records: list[AuditRecord], batch_size: int, flush_interval_s: float) -> dict[str, object]:
    """Records per second from submit() of the first record to stop() having written the last."""
    with AuditStore(url) as store:
        writer = AuditWriter(store, batch_size=batch_size, flush_interval_s=flush_interval_s)
        writer.start()
        t0 = time.perf_counter()
        for r in records:
            writer.submit(r)
        writer.stop(timeout_s=600)
        elapsed = time.perf_counter() - t0
        assert writer.stats.inserted == len(records), "benchmark needs an empty database"
        batches = writer.stats.batches
    return {
        "batch_size": batch_size,
        "flush_interval_s": flush_interval_s,
        "records": len(records),
        "batches": batches,
        "seconds": round(elapsed, 3),
        "rec_per_s": _rate(len(records), elapsed),
    }


def bench_zenoh(
    records: list[AuditRecord], batch_size: int, flush_interval_s: float, db: Path, block: bool
) -> dict[str, object]:
    """Records per second published over a loopback Zenoh router into the Ingest, until all are stored.

    With `block` the publisher uses CongestionControl.BLOCK; zenoh's default for put is DROP, which loses
    messages as soon as the subscriber (JSON decoding on its callback thread) falls behind.
    """
    import socket

    import zenoh
    from cloud_audit.ingest import Ingest
    from mindcavs_proto import Keys, encode
    from mindcavs_proto.bus import open_session, publish
    from mindcavs_proto.settings import ZenohSettings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    keys = Keys("bench")
    client = ZenohSettings(zenoh_connect=endpoint, region="bench")
    with (
        open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=endpoint)),
        AuditStore(f"sqlite:///{db}") as store,
        open_session(client) as sink,
        open_session(client) as source,
    ):
        ingest = Ingest(sink, keys, AuditWriter(store, batch_size, flush_interval_s))
        ingest.start()
        time.sleep(0.5)  # let the subscription reach the router
        t0 = time.perf_counter()
        for r in records:
            if block:
                source.put(keys.audit(r.mec_id), encode(r), congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                publish(source, keys.audit(r.mec_id), r)
        published_s = time.perf_counter() - t0
        last, last_change = -1, time.perf_counter()
        # Wait until everything arrived, or nothing more arrived for 1 s (the rest was dropped on the way).
        while ingest.writer.stats.received < len(records) and time.perf_counter() - last_change < 1.0:
            if ingest.writer.stats.received != last:
                last, last_change = ingest.writer.stats.received, time.perf_counter()
            time.sleep(0.001)
        received_s = time.perf_counter() - t0 if ingest.writer.stats.received == len(records) else last_change - t0
        stats = ingest.stop()
        elapsed = time.perf_counter() - t0
    return {
        "congestion_control": "BLOCK" if block else "DROP (default)",
        "records": len(records),
        "received": stats.received,
        "inserted": stats.inserted,
        "publish_seconds": round(published_s, 3),
        "seconds_to_stored": round(elapsed, 3),
        "rec_per_s": _rate(stats.inserted, received_s),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--records", type=int, default=20_000)
    parser.add_argument("--postgres", help="also measure this PostgreSQL URL (tables are created in it)")
    parser.add_argument("--zenoh", action="store_true", help="also measure publish -> Zenoh -> ingest -> SQLite")
    args = parser.parse_args()

    records = sample_records("bench", args.records)
    few = records[: min(len(records), 2000)]  # one commit per record is slow; a smaller sample is enough
    out: dict[str, object] = {"python": platform.python_version(), "machine": platform.machine(), "sqlite": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for level in ("FULL", "NORMAL"):
            store_module.SQLITE_SYNCHRONOUS = level  # read by the connect listener of stores opened after this

            def url(name: str, level: str = level) -> str:
                return f"sqlite:///{Path(tmp) / f'{level}-{name}.sqlite'}"

            out["sqlite"][level] = {  # type: ignore[index]
                "append_batch_1": bench_append(url("b1"), few, 1),
                "append_batch_100": bench_append(url("b100"), records, 100),
                "append_batch_1000": bench_append(url("b1000"), records, 1000),
                "writer_default": bench_writer(url("w"), records, 100, 0.2),
            }
        store_module.SQLITE_SYNCHRONOUS = "FULL"
        if args.zenoh:
            out["zenoh_ingest_sqlite_full"] = [
                bench_zenoh(records, 100, 0.2, Path(tmp) / f"zenoh-{block}.sqlite", block) for block in (False, True)
            ]
    if args.postgres:

        def renamed(rs: list[AuditRecord], tag: str) -> list[AuditRecord]:
            # One database for all PostgreSQL cases: keep their keys apart (hashes go stale, which is fine here).
            return [r.model_copy(update={"mec_id": tag, "record_id": f"{tag}-{time.time_ns()}-{r.seq}"}) for r in rs]

        out["postgres"] = {
            "append_batch_1": bench_append(args.postgres, renamed(few, f"pg1-{time.time_ns()}"), 1),
            "append_batch_100": bench_append(args.postgres, renamed(records, f"pg100-{time.time_ns()}"), 100),
            "writer_default": bench_writer(args.postgres, renamed(records, f"pgw-{time.time_ns()}"), 100, 0.2),
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
