"""Several vehicles per vehicle-agent process through the real launcher: the same telemetry byte for byte."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from ._helpers import alive, parse_pids, read_until, run_mindcavs, start_mindcavs, wait_for_log

pytestmark = pytest.mark.e2e


def _run(out: Path, scenario: str, *extra: str) -> tuple[bytes, dict, set[str]]:
    proc = run_mindcavs("run", "--scenario", scenario, "--mode", "mind", "--runs", "1", "--seed", "0",
                        "--rerun", "off", "--out", str(out), *extra)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    agents = {n for n in parse_pids(proc.stdout) if n.startswith("vehicle-agent")}
    return (Path(run["dir"]) / "telemetry.jsonl").read_bytes(), run, agents


def _twelve(tmp_path: Path) -> Path:
    scenario = tmp_path / "x12.toml"
    made = run_mindcavs("scenario", "generate", "--vehicles", "12", "--lanes", "4", "--seed", "3",
                        "--out", str(scenario))
    assert made.returncode == 0, made.stdout + made.stderr
    return scenario


def test_twelve_vehicles_four_or_six_per_process_drive_exactly_as_one_per_process(tmp_path):
    scenario = _twelve(tmp_path)
    alone, run_alone, agents_alone = _run(tmp_path / "one", str(scenario), "--vehicles-per-process", "1")
    hosted, run_hosted, agents_hosted = _run(tmp_path / "four", str(scenario), "--vehicles-per-process", "4")
    assert agents_alone == {f"vehicle-agent-V{i}" for i in range(1, 13)}
    assert agents_hosted == {"vehicle-agents-1", "vehicle-agents-2", "vehicle-agents-3"}
    for run in (run_alone, run_hosted):
        assert run["completed"] and run["failed_agents"] == [], run
    assert run_hosted["decisions"] == run_alone["decisions"]
    assert hosted == alone
    log = (tmp_path / "four" / "logs" / "vehicle-agents-3.log").read_text()
    assert "drives 4 vehicles in this process: V9, V10, V11, V12" in log
    # six per process run on the default four threads: two of them take two vehicles in turn
    paired, run_paired, agents_paired = _run(tmp_path / "six", str(scenario), "--vehicles-per-process", "6")
    assert agents_paired == {"vehicle-agents-1", "vehicle-agents-2"}
    assert run_paired["completed"] and run_paired["decisions"] == run_alone["decisions"]
    assert paired == alone


def test_s2_is_the_same_with_its_two_vehicles_in_one_process(tmp_path):
    default, run_default, agents_default = _run(tmp_path / "default", "S2")
    hosted, _, agents_hosted = _run(tmp_path / "hosted", "S2", "--vehicles-per-process", "2")
    assert agents_default == {"vehicle-agent-V1", "vehicle-agent-V2"}  # S1-S4 keep one process per vehicle
    assert agents_hosted == {"vehicle-agents-1"}
    assert run_default["completed"]
    assert hosted == default


def test_a_killed_agent_process_fails_exactly_its_vehicles_and_the_run_finishes(tmp_path):
    out = tmp_path / "kill"
    proc = start_mindcavs("run", "--scenario", str(_twelve(tmp_path)), "--mode", "ia", "--runs", "1", "--seed", "0",
                          "--rerun", "off", "--out", str(out), "--vehicles-per-process", "4")
    seen = read_until(proc, "All services alive")
    assert "vehicle-agents-2 drives V5, V6, V7, V8" in " ".join(seen.split())  # the console may wrap it
    pids = parse_pids(seen)
    wait_for_log(out / "logs" / "vehicle-agents-2.log", "V8: run ")  # the run has started for its vehicles
    os.kill(pids["vehicle-agents-2"], signal.SIGKILL)
    rest, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, seen + rest
    assert "vehicle-agents-2 died" in rest
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["failed_agents"] == ["V5", "V6", "V7", "V8"], run
    assert not [n for n, pid in pids.items() if alive(pid)]
