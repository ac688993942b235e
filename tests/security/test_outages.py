"""Outages whose effect does not depend on the wall clock: the whole stack as real processes (launcher, router)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from .conftest import e2e_helpers

pytestmark = pytest.mark.e2e


def _run(out: Path, *args: str) -> dict:
    proc = e2e_helpers.run_mindcavs("run", "--rerun", "off", "--out", str(out), *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    return run


def _statuses(run: dict) -> set[str]:
    frames = [json.loads(line) for line in (Path(run["dir"]) / "telemetry.jsonl").read_text().splitlines()]
    return {v.get("status") for f in frames for v in f["vehicles"]}


def test_the_same_seed_and_the_same_declared_outage_give_byte_identical_telemetry(tmp_path):
    """S2 requests at step 0; the arbiter is unreachable from 0.1 s for 1 s, so that batch is lost."""
    fault = "arbiter-down@0.1s:1s"
    first = _run(tmp_path / "a", "--scenario", "S2", "--mode", "mind", "--seed", "0", "--fault", fault)
    second = _run(tmp_path / "b", "--scenario", "S2", "--mode", "mind", "--seed", "0", "--fault", fault)
    a = (Path(first["dir"]) / "telemetry.jsonl").read_bytes()
    assert a == (Path(second["dir"]) / "telemetry.jsonl").read_bytes()
    assert "fallback" in _statuses(first)  # the outage happened, in sim time
    assert first["completed"] and first["gap_violations"] == 0, first
    assert json.loads((Path(first["dir"]) / "manifest.json").read_text())["fault"] == fault  # the run says so


def test_a_bad_fault_is_refused_with_a_message(tmp_path):
    proc = e2e_helpers.run_mindcavs("run", "--fault", "arbiter-down@soon", "--out", str(tmp_path))
    assert proc.returncode == 2 and "--fault" in proc.stdout, proc.stdout


def test_sigkill_of_the_arbiter_mid_s4_holds_the_clock_and_keeps_the_clean_outcome(tmp_path):
    """Old code: the conductor kept stepping during the restart, so the outcome depended on its duration."""
    clean = _run(tmp_path / "clean", "--scenario", "S4", "--mode", "mind", "--seed", "7")
    out = tmp_path / "kill"
    proc = e2e_helpers.start_mindcavs("run", "--out", str(out), "--scenario", "S4", "--mode", "mind", "--seed", "7",
                                      "--rerun", "off")
    seen = e2e_helpers.read_until(proc, "sim-conductor pid=")
    pids = e2e_helpers.parse_pids(seen)
    e2e_helpers.wait_for_decision(out / "logs" / "mec-arbiter.log", 50)  # mid-run: S4 decides to ~150
    os.kill(pids["mec-arbiter"], signal.SIGKILL)
    rest, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, seen + rest
    assert "mec-arbiter exited" in rest and "restarting" in rest
    conductor_log = (out / "logs" / "sim-conductor.log").read_text()
    assert "holding the clock" in conductor_log and "resumes" in conductor_log, conductor_log
    (killed,) = json.loads((out / "results.json").read_text())["runs"]
    assert killed["completed"] == clean["completed"] is True, (clean, killed)
    assert killed["gap_violations"] == 0, killed
    assert not [n for n, pid in pids.items() if e2e_helpers.alive(pid)]
