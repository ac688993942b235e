"""cloud-audit as a real process: Zenoh in, HTTP out, SQLite file left behind; and its start-up refusals."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import AuditStore
from mindcavs_proto import Keys
from mindcavs_proto.bus import alive_instances, publish
from mindcavs_proto.settings import ZenohSettings

START_TIMEOUT_S = 30.0


def audit_env(**settings: str) -> dict[str, str]:
    """The test's environment without stray AUDIT_* values, plus the given settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AUDIT_")}
    return env | settings


def start_service(env: dict[str, str], log_path: Path) -> subprocess.Popen[bytes]:
    log_file = log_path.open("wb")
    try:
        return subprocess.Popen([sys.executable, "-m", "cloud_audit"], env=env, stdout=log_file, stderr=log_file)
    finally:
        log_file.close()  # the child holds its own copy


def wait_until(condition, timeout_s: float, what: str, proc: subprocess.Popen[bytes], log_path: Path):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"cloud-audit exited with {proc.returncode}:\n{log_path.read_text()}"
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}:\n{log_path.read_text()}")


def test_service_ingests_over_zenoh_serves_http_and_flushes_on_sigterm(
    tmp_path: Path, zenoh_session, zenoh_settings: ZenohSettings, free_port
) -> None:
    db_path = tmp_path / "audit.sqlite"
    port = free_port()
    log_path = tmp_path / "cloud-audit.log"
    env = audit_env(
        AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect,
        AUDIT_REGION=zenoh_settings.region,
        AUDIT_DATABASE_URL=f"sqlite:///{db_path}",
        AUDIT_API_PORT=str(port),
        AUDIT_FLUSH_INTERVAL_S="0.05",
    )
    keys = Keys(zenoh_settings.region)
    manifest = sample_manifest("run-it", scenario="S2", mode="mind", seed=11)
    records = sample_records("run-it", 5, mec_id="mec-1")
    proc = start_service(env, log_path)
    try:
        # The token is declared after the subscribers: once it is visible, nothing we publish is missed.
        alive_key = keys.alive("cloud-audit", "main")
        wait_until(
            lambda: alive_key in alive_instances(zenoh_session, keys.alive_all("cloud-audit"), 0.5),
            START_TIMEOUT_S,
            "the liveliness token",
            proc,
            log_path,
        )
        publish(zenoh_session, keys.manifest(manifest.run_id), manifest)
        for record in records:
            publish(zenoh_session, keys.audit(record.mec_id), record)

        base = f"http://127.0.0.1:{port}"

        def run_listed() -> list[dict] | None:
            try:
                runs = httpx.get(f"{base}/runs", timeout=2.0).json()
            except httpx.TransportError:
                return None  # the API may bind a moment after the token
            return runs if runs and runs[0]["records"] == 5 and runs[0]["scenario"] == "S2" else None

        runs = wait_until(run_listed, START_TIMEOUT_S, "the run in GET /runs", proc, log_path)
        assert runs[0]["run_id"] == "run-it" and runs[0]["counts"] == {"ACK": 2, "PLAN": 2, "NACK": 1}
        detail = httpx.get(f"{base}/runs/run-it", timeout=2.0).json()
        assert detail["manifest"]["seed"] == 11
        health = httpx.get(f"{base}/health", timeout=2.0).json()
        assert (health["status"], health["database"], health["records"], health["chains_ok"]) == (
            "ok",
            "sqlite",
            5,
            True,
        )
        assert health["ingest"]["inserted"] == 5 and health["chains"][0]["stored_through_seq"] == 4

        # Records published right before SIGTERM must be flushed, not lost.
        late = sample_records("run-it", 3, mec_id="mec-1", start_seq=5, prev_hash=records[-1].hash)
        for record in late:
            publish(zenoh_session, keys.audit(record.mec_id), record)
        wait_until(
            lambda: httpx.get(f"{base}/health", timeout=2.0).json()["records"] == 8,
            START_TIMEOUT_S,
            "the late records",
            proc,
            log_path,
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    log_text = log_path.read_text()
    assert f"API at http://127.0.0.1:{port}" in log_text
    assert "Traceback" not in log_text
    with AuditStore(f"sqlite:///{db_path}") as store:
        assert store.records("run-it") == records + late
        assert store.get_run("run-it").manifest == manifest
    assert not alive_instances(zenoh_session, keys.alive_all("cloud-audit"), 0.5)  # token gone with the process


def test_sigint_stops_the_service_cleanly_too(tmp_path: Path, zenoh_settings: ZenohSettings, free_port) -> None:
    log_path = tmp_path / "cloud-audit.log"
    port = free_port()
    env = audit_env(
        AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect,
        AUDIT_DATABASE_URL="sqlite://",
        AUDIT_API_PORT=str(port),
    )
    proc = start_service(env, log_path)
    try:

        def healthy() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/health", timeout=1.0).status_code == 200
            except httpx.TransportError:
                return False

        wait_until(healthy, START_TIMEOUT_S, "GET /health", proc, log_path)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in log_path.read_text()


@pytest.mark.parametrize(
    ("settings", "code", "names"),
    [
        ({"AUDIT_DATABASE_URL": "postgresql+psycopg://postgres:s3cret@127.0.0.1:1/none"}, 1, "AUDIT_DATABASE_URL"),
        ({"AUDIT_DATABASE_URL": "sqlite:////nonexistent-dir/x/audit.sqlite"}, 1, "AUDIT_DATABASE_URL"),
        ({"AUDIT_DATABASE_URL": "::not a url::"}, 2, "AUDIT_DATABASE_URL"),
        ({"AUDIT_API_PORT": "http"}, 2, "AUDIT_API_PORT"),
        ({"AUDIT_DATABASE_URL": "sqlite://", "AUDIT_REGION": "a/b"}, 2, "AUDIT_REGION"),
        ({"AUDIT_DATABASE_URL": "sqlite://", "AUDIT_ZENOH_CONNECT": "tcp/127.0.0.1:1"}, 1, "AUDIT_ZENOH_CONNECT"),
    ],
)
def test_bad_configuration_exits_non_zero_with_one_line_naming_the_setting(
    settings: dict[str, str], code: int, names: str
) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cloud_audit"], env=audit_env(**settings), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == code, proc.stderr
    problems = [line for line in proc.stderr.splitlines() if names in line]
    assert len(problems) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "s3cret" not in proc.stderr


def test_a_taken_api_port_exits_1_after_closing_zenoh(zenoh_settings: ZenohSettings) -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        env = audit_env(
            AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect, AUDIT_DATABASE_URL="sqlite://", AUDIT_API_PORT=str(port)
        )
        proc = subprocess.run(
            [sys.executable, "-m", "cloud_audit"], env=env, capture_output=True, text=True, timeout=60
        )
    assert proc.returncode == 1, proc.stderr  # and it exited at all: the Zenoh session was closed
    assert "AUDIT_API_PORT" in proc.stderr and "Traceback" not in proc.stderr


def test_tokens_from_the_environment_guard_the_api(tmp_path: Path, zenoh_settings: ZenohSettings, free_port) -> None:
    log_path = tmp_path / "cloud-audit.log"
    port = free_port()
    env = audit_env(
        AUDIT_ZENOH_CONNECT=zenoh_settings.zenoh_connect,
        AUDIT_DATABASE_URL=f"sqlite:///{tmp_path / 'audit.sqlite'}",
        AUDIT_API_PORT=str(port),
        AUDIT_API_TOKENS="s3cret-read:read,s3cret-admin:admin",
    )
    proc = start_service(env, log_path)
    base = f"http://127.0.0.1:{port}"
    try:

        def answers() -> int | None:
            try:
                return httpx.get(f"{base}/health", timeout=1.0).status_code
            except httpx.TransportError:
                return None

        assert wait_until(answers, START_TIMEOUT_S, "the API", proc, log_path) == 401
        read = {"Authorization": "Bearer s3cret-read"}
        admin = {"Authorization": "Bearer s3cret-admin"}
        assert httpx.get(f"{base}/health", headers=read, timeout=2.0).status_code == 200
        assert httpx.post(f"{base}/runs/none/replay", headers=read, timeout=2.0).status_code == 403
        assert httpx.post(f"{base}/runs/none/replay", headers=admin, timeout=2.0).status_code == 404
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "s3cret" not in log_path.read_text()


def test_migrate_command_and_a_refused_unmigrated_database(tmp_path: Path, zenoh_settings: ZenohSettings) -> None:
    url = f"sqlite:///{tmp_path / 'audit.sqlite'}"
    refused = subprocess.run(
        [sys.executable, "-m", "cloud_audit"],
        env=audit_env(AUDIT_DATABASE_URL=url, AUDIT_AUTO_MIGRATE="false"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode == 1 and "cloud-audit migrate" in refused.stderr, refused.stderr

    migrated = subprocess.run(
        [sys.executable, "-m", "cloud_audit", "migrate"],
        env=audit_env(AUDIT_DATABASE_URL=url),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert migrated.returncode == 0, migrated.stderr
    with AuditStore(url, migrate_schema=False) as store:
        assert store.count_records() == 0
