"""Never lost: cloud-audit killed with SIGKILL mid-ingest, restarted, and the arbiter's resend completes the store.

The arbiter's side of the protocol (docs/audit.md) is played here by `ArbiterSpool`: it keeps every record it
published until an AuditAck covers it, and republishes whatever is unacknowledged when asked to.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import zenoh
from cloud_audit.samples import sample_records
from cloud_audit.store import AuditStore
from mindcavs_proto import AuditAck, AuditRecord, Keys, encode
from mindcavs_proto.bus import alive_instances, query, subscribe
from mindcavs_proto.settings import ZenohSettings

START_TIMEOUT_S = 60.0
RECORDS = 3000
MEC = "mec-k"


class ArbiterSpool:
    """The arbiter's side: spool before publish, prune on ack, resend what no ack covers."""

    def __init__(self, session: zenoh.Session, keys: Keys, mec_id: str) -> None:
        self.session = session
        self.keys = keys
        self.mec_id = mec_id
        self.spool: dict[int, AuditRecord] = {}
        self.latest: AuditAck | None = None
        self.lock = threading.Lock()
        self.resent = 0
        self._sub = subscribe(session, keys.audit_ack(mec_id), AuditAck, lambda ack, _key: self._acked(ack))

    def close(self) -> None:
        self._sub.undeclare()

    def publish(self, record: AuditRecord) -> None:
        with self.lock:
            self.spool[record.seq] = record  # in the arbiter: appended to a file and fsync'ed first
        # BLOCK: under a burst, zenoh's default (DROP) would lose records before they ever reach the cloud.
        self.session.put(self.keys.audit(self.mec_id), encode(record), congestion_control=zenoh.CongestionControl.BLOCK)

    def _acked(self, ack: AuditAck) -> None:
        if ack.highest_seq is None:
            return
        missing = {s for r in ack.missing for s in range(r.first, r.last + 1)}
        with self.lock:
            if self.latest is None or ack.wall_time_unix_s >= self.latest.wall_time_unix_s:
                self.latest = ack
            for seq in [s for s in self.spool if s <= ack.highest_seq and s not in missing]:
                del self.spool[seq]

    def unacknowledged(self) -> list[AuditRecord]:
        with self.lock:
            return [self.spool[s] for s in sorted(self.spool)]

    def resend(self) -> int:
        """Ask the cloud what it has (the ack queryable), then republish everything it does not have."""
        ack = query(self.session, self.keys.audit_ack(self.mec_id), None, AuditAck, 5.0)
        if ack is not None:
            self._acked(ack)
        pending = self.unacknowledged()
        for record in pending:
            self.session.put(
                self.keys.audit(self.mec_id), encode(record), congestion_control=zenoh.CongestionControl.BLOCK
            )
        self.resent += len(pending)
        return len(pending)


def audit_env(**settings: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AUDIT_")}
    return env | settings


def start(env: dict[str, str], log_path: Path) -> subprocess.Popen[bytes]:
    with log_path.open("ab") as log_file:
        return subprocess.Popen([sys.executable, "-m", "cloud_audit"], env=env, stdout=log_file, stderr=log_file)


def wait_until(condition, what: str, proc: subprocess.Popen[bytes] | None, log_path: Path, timeout_s=START_TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None:
            assert proc.poll() is None, f"cloud-audit exited with {proc.returncode}:\n{log_path.read_text()}"
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}:\n{log_path.read_text()[-4000:]}")


def stored(base: str) -> int:
    try:
        return int(httpx.get(f"{base}/health", timeout=2.0).json()["records"] or 0)
    except (httpx.TransportError, ValueError, KeyError, TypeError):
        return 0


def test_sigkill_mid_ingest_then_restart_and_resend_stores_every_record_exactly_once(
    database_url: str, tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings, free_port
) -> None:
    keys = Keys(zenoh_settings.region)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    log_path = tmp_path / "cloud-audit.log"
    env = audit_env(
        AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect,
        AUDIT_REGION=zenoh_settings.region,
        AUDIT_DATABASE_URL=database_url,
        AUDIT_API_PORT=str(port),
        AUDIT_FLUSH_INTERVAL_S="0.05",
        AUDIT_ACK_INTERVAL_S="0.5",
    )
    records = sample_records("run-k", RECORDS, mec_id=MEC)
    alive_key = keys.alive("cloud-audit", "main")

    def token_visible() -> bool:
        return alive_key in alive_instances(zenoh_session, keys.alive_all("cloud-audit"), 0.5)

    arbiter = ArbiterSpool(zenoh_session, keys, MEC)
    proc = start(env, log_path)
    try:
        wait_until(token_visible, "the first liveliness token", proc, log_path)
        wait_until(
            lambda: stored(base) == 0 and httpx.get(f"{base}/health").status_code == 200, "the API", proc, log_path
        )

        # First half at full speed; SIGKILL as soon as part of it is stored: the rest is in flight or queued.
        publisher = threading.Thread(target=lambda: [arbiter.publish(r) for r in records[: RECORDS // 2]])
        publisher.start()
        wait_until(lambda: stored(base) >= 100, "the first stored records", proc, log_path)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        publisher.join()
        # Second half while the cloud is down: lost on the wire, kept in the arbiter's spool.
        for record in records[RECORDS // 2 :]:
            arbiter.publish(record)

        with AuditStore(database_url, migrate_schema=False) as store:
            after_kill = store.count_records()
        assert 100 <= after_kill < RECORDS  # the kill really interrupted the ingest

        proc = start(env, log_path)
        wait_until(token_visible, "the liveliness token after the restart", proc, log_path)
        # The arbiter sees the token come back: it resends what no ack covers, until an ack covers everything.
        for _ in range(5):  # a resend can itself be cut short: the arbiter resends periodically until acked
            if arbiter.resend() == 0:
                break
            deadline = time.monotonic() + 30.0
            while arbiter.unacknowledged() and time.monotonic() < deadline:
                assert proc.poll() is None, log_path.read_text()[-4000:]
                time.sleep(0.05)
        assert arbiter.unacknowledged() == []
        assert arbiter.latest is not None
        assert (arbiter.latest.stored_through_seq, arbiter.latest.stored_through_hash) == (
            RECORDS - 1,
            records[-1].hash,
        )
        assert RECORDS - after_kill <= arbiter.resent  # at least everything missing was sent again

        verify = httpx.get(f"{base}/runs/run-k/verify", timeout=30.0).json()
        assert (verify["ok"], verify["records"], verify["first_bad_seq"]) == (True, RECORDS, None)
        health = httpx.get(f"{base}/health", timeout=5.0).json()
        assert health["chains_ok"] is True and health["issues"] == {}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, log_path.read_text()[-4000:]
    finally:
        arbiter.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    with AuditStore(database_url, migrate_schema=False) as store:
        assert store.count_records() == RECORDS
        assert store.seq_islands() == [(MEC, 0, RECORDS - 1)]  # every (mec_id, seq) exactly once, no gap
        assert store.records("run-k") == records


@pytest.fixture(autouse=True)
def _no_stray_audit_env(monkeypatch) -> None:
    for key in [k for k in os.environ if k.startswith("AUDIT_")]:
        monkeypatch.delenv(key)
