"""The whole stack as real processes over a real Zenoh router: S1-S3 in ia and mind modes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from ._helpers import alive, parse_pids, read_until, run_mindcavs, start_mindcavs, wait_for_log


def read_results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def read_frames(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


pytestmark = pytest.mark.e2e

RUN_KEYS = {
    "run_id", "scenario", "mode", "seed", "completed", "completion_time_s", "gap_violations",
    "unnecessary_braking", "unnecessary_braking_windowed", "decisions", "dir",
}
SERVICES = {"router", "cloud-audit", "mec-arbiter", "vehicle-agent-V1", "vehicle-agent-V2"}


def _check_contract(out: Path, scenario: str, mode: str) -> dict:
    results = read_results(out)
    (run,) = [r for r in results["runs"] if r["scenario"] == scenario and r["mode"] == mode]
    assert RUN_KEYS <= set(run)
    assert set(run["decisions"]) == {"ACK", "PLAN", "NACK"}
    summary = results["summary"][scenario][mode]
    for metric in ("completion_time_s", "gap_violations", "unnecessary_braking", "unnecessary_braking_windowed"):
        assert {"mean", "std", "ci95"} <= set(summary[metric])
    run_dir = Path(run["dir"])
    assert (run_dir / "manifest.json").is_file()
    frames = read_frames(run_dir / "telemetry.jsonl")
    assert frames[0]["step"] == 0 and frames[0]["sim_time_s"] == 0
    assert {"vehicle_id", "x_m", "y_m", "speed_mps", "lane", "heading_rad"} <= set(frames[0]["vehicles"][0])
    steps = [f["step"] for f in frames]
    assert steps == list(range(len(frames)))
    return run


def test_s1_ia_reaches_lane_4_with_separate_processes_and_leaves_none(tmp_path):
    out = tmp_path / "s1"
    proc = run_mindcavs("run", "--scenario", "S1", "--mode", "ia", "--runs", "1", "--seed", "0", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    pids = parse_pids(proc.stdout)
    assert SERVICES <= set(pids) and len(set(pids.values())) == len(pids)
    assert not [name for name, pid in pids.items() if alive(pid)]
    run = _check_contract(out, "S1", "ia")
    assert run["completed"] and run["completion_time_s"] < 60
    last = read_frames(Path(run["dir"]) / "telemetry.jsonl")[-1]
    assert {v["vehicle_id"]: v["lane"] for v in last["vehicles"]}["V1"] == 4
    assert "S1-ia-s0" in proc.stdout  # the printed table

    again = tmp_path / "s1-again"
    proc2 = run_mindcavs("run", "--scenario", "S1", "--mode", "ia", "--runs", "1", "--seed", "0", "--out", str(again))
    assert proc2.returncode == 0, proc2.stdout + proc2.stderr
    first = (out / "S1-ia-s0" / "telemetry.jsonl").read_bytes()
    assert first == (again / "S1-ia-s0" / "telemetry.jsonl").read_bytes()


@pytest.mark.parametrize(("scenario", "mode"), [("S1", "mind"), ("S2", "ia"), ("S2", "mind"), ("S3", "ia"),
                                                ("S3", "mind"), ("S1", "fcfs"), ("S2", "fcfs"), ("S3", "fcfs"),
                                                ("S1", "marl")])
def test_scenarios_run_end_to_end(tmp_path, scenario, mode):
    out = tmp_path / f"{scenario}-{mode}"
    proc = run_mindcavs("run", "--scenario", scenario, "--mode", mode, "--runs", "1", "--seed", "0", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run = _check_contract(out, scenario, mode)
    assert run["completed"], run
    if mode in ("mind", "fcfs"):
        assert run["decisions"]["ACK"] + run["decisions"]["PLAN"] >= 1
        assert run["gap_violations"] == 0
        assert (out / "audit.sqlite").is_file()
    assert not [n for n, pid in parse_pids(proc.stdout).items() if alive(pid)]


def test_s4_dense_weave_runs_six_agents_and_mind_keeps_every_gap(tmp_path):
    """Six vehicle-agent processes; seed 7 is one of the S4 runs MIND-CAVs resolves (docs/evaluation.md)."""
    out = tmp_path / "s4"
    proc = run_mindcavs("run", "--scenario", "S4", "--mode", "mind", "--seed", "7", "--rerun", "off", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert {f"vehicle-agent-V{i}" for i in range(1, 7)} <= set(parse_pids(proc.stdout))
    run = _check_contract(out, "S4", "mind")
    assert run["completed"] and run["gap_violations"] == 0, run
    assert run["decisions"]["NACK"] >= 1 and run["decisions"]["PLAN"] >= 1  # resolved by arbitration


def test_unknown_mode_exits_non_zero_with_a_message(tmp_path):
    proc = run_mindcavs("run", "--scenario", "S1", "--mode", "teleport", "--out", str(tmp_path))
    assert proc.returncode == 2 and "unknown mode" in proc.stdout


def _start_launcher(out: Path, *args: str) -> subprocess.Popen[str]:
    return start_mindcavs("run", "--out", str(out), *args)


def _wait_for_frames(path: Path, frames: int, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists() or path.read_text().count("\n") < frames:
        assert time.monotonic() < deadline, f"{path} did not reach {frames} frames"
        time.sleep(0.01)


def test_ctrl_c_tears_everything_down(tmp_path):
    proc = _start_launcher(tmp_path / "int", "--scenario", "S3", "--mode", "mind")
    seen = read_until(proc, "All services alive")
    pids = parse_pids(seen)
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130, seen + rest
    assert not [n for n, pid in pids.items() if alive(pid)]


def test_killed_arbiter_is_restarted_and_the_run_finishes(tmp_path):
    """SIGKILL the arbiter mid-run: vehicles fall back (visible in telemetry), nobody comes closer than d_safe,
    the arbiter is restarted and every run still ends cleanly."""
    out = tmp_path / "kill"
    proc = _start_launcher(out, "--scenario", "S3", "--mode", "mind", "--runs", "3", "--rerun", "off")
    seen = read_until(proc, "sim-conductor pid=")
    pids = parse_pids(seen)
    # mid-run for sure, however loaded the machine: the second run has started and requests are pending (the
    # telemetry file of a run is written when it ends, so waiting for it could land the kill after the last run)
    wait_for_log(out / "logs" / "mec-arbiter.log", "run S3-mind-s1 started")
    os.kill(pids["mec-arbiter"], signal.SIGKILL)
    rest, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, seen + rest
    assert "mec-arbiter exited" in rest and "restarting" in rest
    runs = read_results(out)["runs"]
    assert len(runs) == 3 and all(r["gap_violations"] == 0 for r in runs), runs
    statuses = {v.get("status") for r in runs for f in read_frames(Path(r["dir"]) / "telemetry.jsonl")
                for v in f["vehicles"]}
    assert "fallback" in statuses, statuses
    assert not [n for n, pid in pids.items() if alive(pid)]


def test_killed_conductor_stops_the_run_with_a_clear_error(tmp_path):
    proc = _start_launcher(tmp_path / "cond", "--scenario", "S3", "--mode", "ia")
    seen = read_until(proc, "All services alive")
    pids = parse_pids(seen)
    seen += read_until(proc, "sim-conductor pid=")
    conductor_pid = int(seen.rsplit("sim-conductor pid=", 1)[1].split()[0])
    assert conductor_pid, "conductor process not found"
    os.kill(conductor_pid, signal.SIGKILL)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1, seen + rest
    assert "sim-conductor exited with code" in rest
    assert not [n for n, pid in pids.items() if alive(pid)]


def test_evaluate_writes_table_figures_report_and_resumes(tmp_path):
    out = tmp_path / "eval"
    proc = run_mindcavs("evaluate", "--runs", "2", "--out", str(out), timeout_s=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    evaluation = json.loads((out / "evaluation.json").read_text())
    modes = {r["mode"] for r in evaluation["runs"]}
    assert len(evaluation["runs"]) == 3 * len(modes) * 2
    for name in ("table.md", "table.csv", "report.md", "S1_results.png", "S2_results.png", "S3_results.png"):
        assert (out / name).stat().st_size > 0, name
    telemetry = out / "S1-ia-s0" / "telemetry.jsonl"
    before = telemetry.stat().st_mtime_ns
    again = run_mindcavs("evaluate", "--runs", "2", "--out", str(out), timeout_s=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert telemetry.stat().st_mtime_ns == before  # kept, not redone


def _audit_rows(db: Path) -> list[tuple[str, str, int]]:
    import sqlite3

    with sqlite3.connect(db) as conn:
        return conn.execute("SELECT run_id, mec_id, seq FROM audit_records").fetchall()


def test_killed_audit_service_loses_no_record(tmp_path):
    """SIGKILL cloud-audit mid-run: it is restarted, the arbiter resends what was not acknowledged, and the
    store ends with every decision of every run exactly once and an intact chain."""
    out = tmp_path / "audit-kill"
    proc = _start_launcher(out, "--scenario", "S2", "--mode", "mind", "--runs", "6", "--rerun", "off")
    seen = read_until(proc, "sim-conductor pid=")
    pids = parse_pids(seen)
    _wait_for_frames(out / "S2-mind-s0" / "telemetry.jsonl", 1)  # the first run is done, the others follow
    os.kill(pids["cloud-audit"], signal.SIGKILL)
    rest, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, seen + rest
    assert "cloud-audit exited" in rest and "restarting" in rest
    decided = sum(sum(r["decisions"].values()) for r in read_results(out)["runs"])
    assert decided >= 6 * 2  # S2 in mind mode: two decisions per run
    rows = _audit_rows(out / "audit.sqlite")
    assert len(rows) == len(set(rows)) == decided
    seqs = sorted(seq for _, _, seq in rows)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no gap in the chain
    from cloud_audit.store import AuditStore
    from mindcavs_proto.security import load_bundle

    (key_set,) = (out / "keys").iterdir()  # security is on by default: the launch's fresh key set
    root = load_bundle(key_set / "trust.json").root
    store = AuditStore(f"sqlite:///{out / 'audit.sqlite'}", migrate_schema=False)
    try:
        for run_id in {r for r, _, _ in rows}:
            # signed by the MEC and reaching its final checkpoint, although cloud-audit died mid-run
            report = store.verify_run(run_id, roots=[root])
            assert report.ok and not report.missing, (run_id, report)
            assert report.authenticated == {"mec-1": True}, (run_id, report)
        assert store.quarantined() == []
        # the conductor resent what the store missed: every run inspectable from the store alone
        for run in read_results(out)["runs"]:
            detail = store.get_run(run["run_id"])
            assert detail is not None and detail.manifest is not None and detail.metrics is not None, run["run_id"]
            assert detail.telemetry_frames == run["steps"], run["run_id"]
    finally:
        store.close()
    assert not [n for n, pid in pids.items() if alive(pid)]
