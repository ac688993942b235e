"""Forensics end to end: record an S2 mind run, then ask the audit API to verify and replay it (real arbiter)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.e2e
BIN = Path(sys.executable).parent


def _start(argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as fh:
        return subprocess.Popen(argv, env={**os.environ, **env}, stdout=fh, stderr=subprocess.STDOUT)


def test_verify_and_replay_a_recorded_s2_run(tmp_path, free_port):
    out = tmp_path / "s2"
    proc = subprocess.run([str(BIN / "mindcavs"), "run", "--scenario", "S2", "--mode", "mind", "--rerun", "off",
                           "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    endpoint, api_port = f"tcp/127.0.0.1:{free_port()}", free_port()
    zenoh = {"AUDIT_ZENOH_CONNECT": endpoint, "ARBITER_ZENOH_CONNECT": endpoint}
    procs = [_start([sys.executable, "-m", "mindcavs.router", "--listen", endpoint], {}, tmp_path / "router.log")]
    try:
        time.sleep(0.5)
        procs.append(_start([sys.executable, "-m", "mec_arbiter"], {**zenoh, "ARBITER_STATE_DIR": str(tmp_path / "st")},
                            tmp_path / "arbiter.log"))
        procs.append(_start([sys.executable, "-m", "cloud_audit"], {
            **zenoh, "AUDIT_DATABASE_URL": f"sqlite:///{out / 'audit.sqlite'}", "AUDIT_API_PORT": str(api_port),
            "AUDIT_API_TOKENS": "r:read,a:admin"}, tmp_path / "audit.log"))
        base = f"http://127.0.0.1:{api_port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/health", headers={"Authorization": "Bearer r"}).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, (tmp_path / "audit.log").read_text()
            time.sleep(0.2)
        read, admin = {"Authorization": "Bearer r"}, {"Authorization": "Bearer a"}
        assert httpx.get(f"{base}/runs").status_code == 401
        verify = httpx.get(f"{base}/runs/S2-mind-s0/verify", headers=read).json()
        assert verify["ok"] and verify["records"] >= 2 and verify["first_bad_seq"] is None
        assert httpx.post(f"{base}/runs/S2-mind-s0/replay", headers=read).status_code == 403
        time.sleep(1.0)  # the arbiter's replay queryable is declared before its liveliness; give it a moment
        replay = httpx.post(f"{base}/runs/S2-mind-s0/replay", headers=admin, timeout=60).json()
        assert replay["total"] == verify["records"] and replay["matched"] == replay["total"], replay
        assert replay["mismatches"] == []
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                assert p.wait(timeout=15) == 0
            except subprocess.TimeoutExpired:
                p.kill()
                raise
