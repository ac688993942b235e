"""Forensics end to end: record an S2 mind run, then `mindcavs serve` its store and ask the audit API to verify
and replay it (the real arbiter re-decides), with token scopes; nothing is left running afterwards."""

from __future__ import annotations

import re
import signal

import httpx
import pytest

from ._helpers import alive, parse_pids, read_until, run_mindcavs, start_mindcavs

pytestmark = pytest.mark.e2e


def test_serve_verifies_and_replays_a_recorded_s2_run(tmp_path, free_port):
    out = tmp_path / "s2"
    proc = run_mindcavs("run", "--scenario", "S2", "--mode", "mind", "--rerun", "off", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    api_port = free_port()
    serve = start_mindcavs("serve", "--out", str(out), "--api-port", str(api_port), "--read-token", "r")
    try:
        seen = read_until(serve, "Serving")
        pids = parse_pids(seen)
        assert {"router", "cloud-audit", "mec-arbiter"} <= set(pids), seen
        admin_token = re.search(r"Bearer (\S+)", seen).group(1)
        base = f"http://127.0.0.1:{api_port}"
        assert base in seen
        read, admin = {"Authorization": "Bearer r"}, {"Authorization": f"Bearer {admin_token}"}
        assert httpx.get(f"{base}/runs").status_code == 401
        assert "S2-mind-s0" in {r["run_id"] for r in httpx.get(f"{base}/runs", headers=read).json()}
        verify = httpx.get(f"{base}/runs/S2-mind-s0/verify", headers=read).json()
        assert verify["ok"] and verify["records"] >= 2 and verify["first_bad_seq"] is None
        assert httpx.post(f"{base}/runs/S2-mind-s0/replay", headers=read).status_code == 403
        replay = httpx.post(f"{base}/runs/S2-mind-s0/replay", headers=admin, timeout=60).json()
        assert replay["total"] == verify["records"] and replay["matched"] == replay["total"], replay
        assert replay["mismatches"] == []
    finally:
        serve.send_signal(signal.SIGINT)
        rest, _ = serve.communicate(timeout=30)
    assert serve.returncode == 0, rest
    assert not [n for n, pid in pids.items() if alive(pid)]
