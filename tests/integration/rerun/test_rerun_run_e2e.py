"""`mindcavs run --rerun save|off` end to end: every run leaves a recording that tells its story, and recording
never changes the simulation (telemetry.jsonl is byte-identical with and without it).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario, run_id
from rerun_bridge.node import RECORDING_FILE
from rerun_bridge.readback import summarize
from sqlalchemy import create_engine, text

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))


def run_mindcavs(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run([MINDCAVS, *args], capture_output=True, text=True, timeout=timeout_s, env=env)


pytestmark = pytest.mark.e2e


def audit_record_count(db_path: Path, rid: str) -> int:
    engine = create_engine(f"sqlite:///{db_path}")
    try:
        with engine.connect() as conn:
            return int(conn.execute(text("SELECT count(*) FROM audit_records WHERE run_id = :r"), {"r": rid}).scalar())
    finally:
        engine.dispose()


@pytest.fixture(scope="module")
def s1_runs(tmp_path_factory) -> dict[str, Path]:
    """S1 in mind mode, seed 0, once with --rerun save and once with --rerun off."""
    outs = {}
    for mode in ("save", "off"):
        out = tmp_path_factory.mktemp(f"rerun-{mode}")
        result = run_mindcavs("run", "--scenario", "S1", "--mode", "mind", "--seed", "0", "--rerun", mode,
                              "--out", str(out))
        assert result.returncode == 0, f"--rerun {mode}:\n{result.stdout}\n{result.stderr}"
        outs[mode] = out
    return outs


RID = run_id("S1", "mind", 0)


def test_save_writes_a_recording_with_every_decision_of_the_run(s1_runs):
    out = s1_runs["save"]
    path = out / RID / RECORDING_FILE
    assert path.is_file(), f"no {path}; run folder holds {sorted(p.name for p in (out / RID).iterdir())}"
    summary = summarize(path)
    records = audit_record_count(out / "audit.sqlite", RID)
    assert records > 0, "a mind-mode S1 run should have decisions"
    assert len(summary.decisions) == records
    results = json.loads((out / "results.json").read_text())
    (entry,) = [r for r in results["runs"] if r["run_id"] == RID]
    assert len(summary.decisions) == sum(entry["decisions"].values())
    assert summary.vehicles == {v.vehicle_id for v in load_scenario("S1").vehicles}


def test_the_recording_spans_the_telemetry(s1_runs):
    out = s1_runs["save"]
    frames = [json.loads(line) for line in (out / RID / "telemetry.jsonl").read_text().splitlines()]
    summary = summarize(out / RID / RECORDING_FILE)
    assert summary.time_range["step"] == (frames[0]["step"], frames[-1]["step"])
    lo, hi = summary.time_range["sim_time"]
    assert abs(lo - frames[0]["sim_time_s"]) < 1e-6 and abs(hi - frames[-1]["sim_time_s"]) < 1e-6


def test_recording_does_not_change_the_simulation(s1_runs):
    saved = (s1_runs["save"] / RID / "telemetry.jsonl").read_bytes()
    plain = (s1_runs["off"] / RID / "telemetry.jsonl").read_bytes()
    assert saved == plain
    assert not (s1_runs["off"] / RID / RECORDING_FILE).exists()


def test_export_rrd_rebuilds_the_decisions_from_the_store(s1_runs, tmp_path):
    out = s1_runs["save"]
    target = tmp_path / "exported.rrd"
    result = run_mindcavs("export-rrd", RID, "--db", f"sqlite:///{out / 'audit.sqlite'}", "--out", str(target),
                          timeout_s=120)
    assert result.returncode == 0, result.stdout + result.stderr
    exported, live = summarize(target), summarize(out / RID / RECORDING_FILE)
    assert exported.decisions == live.decisions
