"""cloud-audit as a real process with its key and the trust bundle: forged records published on the router never
reach the chain (they are quarantined), genuine ones do, and its acks are signed by it."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
from pathlib import Path

import httpx
from cloud_audit.samples import sample_records, sign_checkpoint, sign_records
from cloud_audit.store import AuditStore
from mindcavs_proto import Keys, SignedAuditAck, seal
from mindcavs_proto.bus import alive_instances, publish, subscribe
from mindcavs_proto.security import (
    Participant,
    Role,
    identity_files,
    issue_deployment,
    load_signer,
    load_verifier,
    message_digest,
)
from mindcavs_proto.settings import ZenohSettings

from .test_audit_service import START_TIMEOUT_S, audit_env, start_service, wait_until


def _signer(folder: Path, subject: str):
    files = identity_files(folder, subject)
    return load_signer(files.key_file, files.cert_file)


def test_forged_records_are_quarantined_and_acks_are_signed(
    tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings, free_port
) -> None:
    keys_dir = tmp_path / "keys"
    issue_deployment(keys_dir, [Participant("mec-1", Role.MEC), Participant("mec-evil", Role.MEC),
                                Participant("cloud-audit", Role.CLOUD_AUDIT), Participant("V1", Role.VEHICLE)])
    mine = identity_files(keys_dir, "cloud-audit")
    mec, evil, vehicle = (_signer(keys_dir, s) for s in ("mec-1", "mec-evil", "V1"))
    verifier = load_verifier(mine.trust_bundle)
    db_path, port, log_path = tmp_path / "audit.sqlite", free_port(), tmp_path / "cloud-audit.log"
    env = audit_env(
        AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect, AUDIT_REGION=zenoh_settings.region,
        AUDIT_DATABASE_URL=f"sqlite:///{db_path}", AUDIT_API_PORT=str(port), AUDIT_FLUSH_INTERVAL_S="0.05",
        AUDIT_KEY_FILE=str(mine.key_file), AUDIT_CERT_FILE=str(mine.cert_file),
        AUDIT_TRUST_BUNDLE=str(mine.trust_bundle),
    )
    keys = Keys(zenoh_settings.region)
    acks: queue.Queue = queue.Queue()
    sub = subscribe(zenoh_session, keys.audit_ack("mec-1"), SignedAuditAck, lambda a, _k: acks.put(a))
    real = sample_records("run-it", 4, mec_id="mec-1")
    forged_copy = seal(real[1].model_copy(update={"rationale": "forged"}))
    proc = start_service(env, log_path)
    try:
        alive_key = keys.alive("cloud-audit", "main")
        wait_until(lambda: alive_key in alive_instances(zenoh_session, keys.alive_all("cloud-audit"), 0.5),
                   START_TIMEOUT_S, "the liveliness token", proc, log_path)
        publish(zenoh_session, keys.audit("mec-1"), sample_records("run-it", 1, mec_id="mec-1")[0])  # unsigned
        publish(zenoh_session, keys.audit("mec-1"), sign_records([forged_copy], evil)[0])  # another MEC's key
        publish(zenoh_session, keys.audit("mec-evil"),
                sign_records(sample_records("run-it", 1, mec_id="mec-evil"), vehicle)[0])  # a vehicle's key
        for signed in sign_records(real, mec):
            publish(zenoh_session, keys.audit("mec-1"), signed)
        publish(zenoh_session, keys.audit_checkpoint("mec-1"), sign_checkpoint(real[-1], mec, final=True))
        base = f"http://127.0.0.1:{port}"

        def ingested() -> dict | None:
            try:
                health = httpx.get(f"{base}/health", timeout=2.0).json()
            except httpx.TransportError:
                return None
            ingest = health.get("ingest") or {}
            return health if ingest.get("inserted") == 4 and ingest.get("quarantined") == 3 else None

        health = wait_until(ingested, START_TIMEOUT_S, "4 stored and 3 quarantined", proc, log_path)
        assert health["ingest"]["checkpoints"] == 1
        assert health["ingest"]["verification"]["unsigned"] == 1
        ack = acks.get(timeout=START_TIMEOUT_S)
        assert verifier.verify("audit-ack", message_digest(ack.ack), ack.envelope)
        report = httpx.get(f"{base}/runs/run-it/verify", timeout=5.0).json()
        assert report["ok"] and report["authenticated"], report
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, log_path.read_text()
    finally:
        sub.undeclare()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with AuditStore(f"sqlite:///{db_path}") as store:
        assert store.records("run-it") == real  # not one forged value
        assert sorted(q.reason for q in store.quarantined()) == ["not_permitted", "unsigned", "wrong_subject"]


def test_a_bad_trust_bundle_exits_2_naming_the_setting(tmp_path: Path) -> None:
    (tmp_path / "trust.json").write_text("{}")
    proc = subprocess.run(
        [sys.executable, "-m", "cloud_audit"],
        env=audit_env(AUDIT_DATABASE_URL=f"sqlite:///{tmp_path / 'a.sqlite'}",
                      AUDIT_TRUST_BUNDLE=str(tmp_path / "trust.json")),
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert "AUDIT_TRUST_BUNDLE" in proc.stderr and "Traceback" not in proc.stderr
