"""Several vehicles per vehicle-agent process through the real launcher: the same telemetry byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ._helpers import parse_pids, run_mindcavs

pytestmark = pytest.mark.e2e


def _run(out: Path, scenario: str, *extra: str) -> tuple[bytes, dict, set[str]]:
    proc = run_mindcavs("run", "--scenario", scenario, "--mode", "mind", "--runs", "1", "--seed", "0",
                        "--rerun", "off", "--out", str(out), *extra)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    agents = {n for n in parse_pids(proc.stdout) if n.startswith("vehicle-agent")}
    return (Path(run["dir"]) / "telemetry.jsonl").read_bytes(), run, agents


def test_twelve_vehicles_four_per_process_drive_exactly_as_one_per_process(tmp_path):
    scenario = tmp_path / "x12.toml"
    made = run_mindcavs("scenario", "generate", "--vehicles", "12", "--lanes", "4", "--seed", "3",
                        "--out", str(scenario))
    assert made.returncode == 0, made.stdout + made.stderr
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


def test_s2_is_the_same_with_its_two_vehicles_in_one_process(tmp_path):
    default, run_default, agents_default = _run(tmp_path / "default", "S2")
    hosted, _, agents_hosted = _run(tmp_path / "hosted", "S2", "--vehicles-per-process", "2")
    assert agents_default == {"vehicle-agent-V1", "vehicle-agent-V2"}  # S1-S4 keep one process per vehicle
    assert agents_hosted == {"vehicle-agents-1"}
    assert run_default["completed"]
    assert hosted == default
