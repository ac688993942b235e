"""Mixed traffic through the real launcher: background vehicles drive without agents, in telemetry, repeatably."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario

from ._helpers import parse_pids, run_mindcavs

pytestmark = pytest.mark.e2e

MIXED = Path(__file__).resolve().parents[1] / "data" / "traffic" / "traffic_n6_c50_g50_s0.toml"


def test_mixed_traffic_completes_with_background_vehicles_and_repeats_byte_for_byte(tmp_path):
    spec = load_scenario(MIXED)
    background = {v.vehicle_id for v in spec.vehicles if not v.connected}
    assert len(background) == 3 and len(spec.vehicles) == 6
    telemetry = []
    for name in ("first", "again"):
        out = tmp_path / name
        proc = run_mindcavs("run", "--scenario", str(MIXED), "--mode", "mind", "--runs", "1", "--seed", "3",
                            "--out", str(out), "--rerun", "off")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        agents = {n.removeprefix("vehicle-agent-") for n in parse_pids(proc.stdout) if n.startswith("vehicle-agent-")}
        assert agents == set(spec.connected_vehicle_ids)  # no agent process for background traffic
        (run,) = json.loads((out / "results.json").read_text())["runs"]
        assert run["completed"] and run["goal_reach_rate"] == 1.0 and run["failed_agents"] == []
        assert run["crashed_vehicles"] == 0
        # generated traffic keeps running after its goals hold: every mode is measured over the whole timeout
        assert not spec.stop_at_goals and run["completion_time_s"] < spec.timeout_s
        assert run["steps"] == round(spec.timeout_s / spec.dt_s) + 1
        path = Path(run["dir"]) / "telemetry.jsonl"
        telemetry.append(path.read_bytes())
        frames = [json.loads(line) for line in path.read_text().splitlines()]
        last = {v["vehicle_id"]: v for v in frames[-1]["vehicles"]}
        assert set(last) == {v.vehicle_id for v in spec.vehicles}
        assert {vid for vid, v in last.items() if v.get("connected") is False} == background
        assert all("status" not in last[vid] for vid in background)  # they send no controls
        first = {v["vehicle_id"]: v for v in frames[0]["vehicles"]}
        for vid in background:
            assert last[vid]["x_m"] > first[vid]["x_m"] + 50.0  # IDM drove them on
    assert telemetry[0] == telemetry[1]
