"""`mindcavs bench arbiter --json` runs end to end (real router, arbiter and echo processes) and prints its figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))


def test_bench_arbiter_prints_every_documented_figure(tmp_path):
    cmd = [MINDCAVS, "bench", "arbiter", "--json", "--samples", "10", "--seconds", "0.5"]
    png = tmp_path / "bench.png"
    done = subprocess.run([*cmd, "--batches", "1", "--plot", str(png)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)
    for n in (10, 50, 200):
        compute = result["compute"][f"plans_{n}"]
        assert compute["samples"] == 10 and sum(compute["kinds"].values()) == 10
        assert 0 < compute["p50_ms"] <= compute["p99_ms"]
    roundtrip = result["roundtrip"]
    assert set(roundtrip) == {"transport_floor", "transport_floor_raw", "vehicles_1", "vehicles_50"}
    assert roundtrip["vehicles_50"]["samples"] == 50 * 5  # every request of 5 steps was answered
    assert roundtrip["transport_floor"]["samples"] == roundtrip["transport_floor_raw"]["samples"] == 5
    assert result["throughput_detail"]["decisions"] == 200 and result["throughput_decisions_per_s"] > 0
    in_process = result["throughput_detail"]["in_process"]  # the same batch decided with no transport
    assert in_process["decisions"] == 200 and in_process["decide_ms"] > 0 and in_process["seal_ms"] > 0
    per_decision_ms = in_process["decide_ms"] + in_process["seal_ms"]  # each rounded to 0.1 us
    assert in_process["decisions_per_s"] == pytest.approx(1000.0 / per_decision_ms, rel=1e-3, abs=0.1)
    assert result["machine"]["python_reference_ms"] > 0
    security = result["security"]  # the load generator's signing and checking outside the timed window
    assert security["security_off_decisions"] == security["security_on_decisions"] == 200
    assert security["security_on_refused_replies"] == 0  # every signed reply checked after the window verified
    assert security["security_on_arbiter_cpu_ms_per_decision"] > 0 and security["arbiter_cpu_cost_pct"] is not None
    bus = result["signing"]["bus"]  # one signature for the decision and its record
    assert bus["per_decision_ms"] == pytest.approx(
        bus["verify_request"]["mean_ms"] + bus["sign_decision"]["mean_ms"], abs=2e-4)
    for n in (1, 50):  # saturated exactly when the vehicles offer more than the measured throughput
        entry = roundtrip[f"vehicles_{n}"]
        assert entry["saturated"] == (entry["offered_per_s"] > result["throughput_decisions_per_s"])
    assert roundtrip["vehicles_1"]["offered_per_s"] == 10.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
