"""Two MEC regions through the real launcher: one arbiter each, plans handed over at the boundary, restarts."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
from pathlib import Path

import httpx
import pytest
from mec_arbiter.replay import redecide_record
from mindcavs_proto import AuditRecord, TelemetryFrame, load_scenario

from ._helpers import alive, parse_pids, read_until, run_mindcavs, start_mindcavs, wait_for_decision

pytestmark = pytest.mark.e2e
SEED = "5"


def _scenario(tmp_path: Path) -> Path:
    """24 vehicles (18 connected) on 4 lanes, the road split in two regions that the traffic crosses mid-run.

    The generator's seed is one whose traffic (with run seed SEED) has decisions that a plan handed over from the
    other region changes, which is what the first test needs to see; any change to how vehicles drive can move
    that (lateral clearance did: seed 11 had such decisions before it, none after; 15 has three)."""
    scenario = tmp_path / "split24.toml"
    made = run_mindcavs("scenario", "generate", "--vehicles", "24", "--connected-share", "0.75", "--goal-share",
                        "0.5", "--lanes", "4", "--seed", "15", "--regions", "2", "--out", str(scenario))
    assert made.returncode == 0, made.stdout + made.stderr
    return scenario


def _records(out: Path) -> list[AuditRecord]:
    with sqlite3.connect(out / "audit.sqlite") as db:
        rows = db.execute("SELECT body FROM audit_records ORDER BY mec_id, seq").fetchall()
    return [AuditRecord.model_validate_json(body) for (body,) in rows]


def _run(out: Path, scenario: Path, *extra: str) -> dict:
    proc = run_mindcavs("run", "--scenario", str(scenario), "--mode", "mind", "--runs", "1", "--seed", SEED,
                        "--rerun", "off", "--out", str(out), *extra)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert {"mec-arbiter-r1", "mec-arbiter-r2"} <= set(parse_pids(proc.stdout))
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    return run


def test_two_regions_hand_plans_over_the_boundary_catch_conflicts_across_it_and_decide_nothing_twice(tmp_path,
                                                                                                   free_port):
    scenario = _scenario(tmp_path)
    boundary_m = load_scenario(scenario).regions.boundaries_m[0]
    run = _run(tmp_path / "out", scenario)
    assert run["failed_agents"] == [] and run["steps"] > 500, run
    records = _records(tmp_path / "out")
    by_mec: dict[str, list[AuditRecord]] = {}
    for record in records:
        by_mec.setdefault(record.mec_id, []).append(record)
    assert set(by_mec) == {"mec-r1", "mec-r2"}  # both regions decided, each in its own audit chain
    for chain in by_mec.values():
        assert [r.seq for r in chain] == list(range(len(chain)))
        assert all(b.prev_hash == a.hash for a, b in zip(chain, chain[1:], strict=False))
    # nothing is decided twice: every request (and directive) has exactly one record, in one region
    ids = [r.request_id for r in records]
    assert len(ids) == len(set(ids))
    decided_by = {r.request_id: r.mec_id for r in records}
    x_at = {}  # (vehicle, step) -> x, from the run's telemetry
    for line in (Path(run["dir"]) / "telemetry.jsonl").read_text().splitlines():
        frame = TelemetryFrame.model_validate_json(line)
        for v in frame.vehicles:
            x_at[(v.vehicle_id, frame.step)] = v.x_m

    honoured_after_crossing = caught = 0
    for record in records:
        handed = [p for p in record.context
                  if decided_by.get(p.request_id, record.mec_id) != record.mec_id and p.vehicle_id != record.vehicle_id]
        # a plan approved west of the boundary, for a vehicle that has crossed it, is in the east's decisions
        honoured_after_crossing += sum(
            1 for p in handed
            if record.mec_id == "mec-r2" and x_at.get((p.vehicle_id, record.step), 0.0) >= boundary_m)
        if handed and record.replay is not None and record.caused_by is None:
            handed_ids = {p.vehicle_id for p in handed}
            blind = record.model_copy(update={"context": tuple(p for p in record.context
                                                               if p.vehicle_id not in handed_ids)})
            decision = redecide_record(blind)
            caught += decision.kind != record.kind or decision.approved_plan != record.approved_plan
    assert honoured_after_crossing > 0
    # at least one decision came out differently because of the neighbour's plans: without the handover it would
    # have approved a plan that conflicts with one approved on the other side of the boundary
    assert caught > 0
    r1_log = (tmp_path / "out" / "logs" / "mec-arbiter-r1.log").read_text()
    assert "no boundary plans" not in r1_log  # every step's handover came in time: decided deterministically
    _forensics_span_both_regions(tmp_path / "out", run["run_id"], records, free_port())

    # The east region behind its own router, linked to the road's (with both routers' logins and the road
    # router's access rules for the link): the same run, byte for byte.
    linked = _run(tmp_path / "linked", scenario, "--region-routers")
    assert "linked to" in (tmp_path / "linked" / "logs" / "router-r2.log").read_text()
    east_env = (tmp_path / "linked" / "logs" / "mec-arbiter-r2.log").read_text()
    assert "no boundary plans" not in east_env
    assert (Path(linked["dir"]) / "telemetry.jsonl").read_bytes() == (Path(run["dir"]) / "telemetry.jsonl").read_bytes()


def _forensics_span_both_regions(out: Path, run_id: str, records: list[AuditRecord], api_port: int) -> None:
    """The audit API of the recorded run verifies and replays both chains, and explains a vehicle in either region."""
    crossed = sorted({r.vehicle_id for r in records if r.mec_id == "mec-r1" and r.caused_by is None}
                     & {r.vehicle_id for r in records if r.mec_id == "mec-r2" and r.caused_by is None})
    assert crossed, "no vehicle was decided in both regions"
    vehicle = crossed[0]
    own = [r for r in records if r.vehicle_id == vehicle]
    first_east = min((r for r in own if r.mec_id == "mec-r2"), key=lambda r: r.step)
    west = [r for r in own if r.mec_id == "mec-r1" and r.effective_step < first_east.effective_step]
    serve = start_mindcavs("serve", "--out", str(out), "--api-port", str(api_port), "--read-token", "r")
    try:
        seen = read_until(serve, "Serving")
        pids = parse_pids(seen)
        admin_token = re.search(r"Bearer (\S+)", seen).group(1)
        admin = {"Authorization": f"Bearer {admin_token}"}
        base, read = f"http://127.0.0.1:{api_port}", {"Authorization": "Bearer r"}
        verify = httpx.get(f"{base}/runs/{run_id}/verify", headers=read, timeout=60).json()
        assert verify["ok"] and verify["records"] == len(records) and verify["problems"] == [], verify
        replay = httpx.post(f"{base}/runs/{run_id}/replay", headers=admin, timeout=300).json()
        assert replay["total"] == len(records) and replay["matched"] == replay["total"], replay

        def explained(record: AuditRecord) -> dict:
            t_s = round(record.effective_step * 0.1, 9)
            answer = httpx.get(f"{base}/runs/{run_id}/vehicles/{vehicle}/explain", params={"t_s": t_s},
                               headers=read, timeout=30)
            assert answer.status_code == 200, answer.text
            return answer.json()["decision"]

        assert explained(first_east)["mec_id"] == "mec-r2"
        if west:
            assert explained(max(west, key=lambda r: r.effective_step))["mec_id"] == "mec-r1"
    finally:
        serve.send_signal(signal.SIGINT)
        rest, _ = serve.communicate(timeout=30)
    assert serve.returncode == 0, rest
    assert not [n for n, pid in pids.items() if alive(pid)]


def test_handover_goes_on_while_the_neighbouring_arbiter_restarts(tmp_path):
    scenario = _scenario(tmp_path)
    out = tmp_path / "kill"
    proc = start_mindcavs("run", "--scenario", str(scenario), "--mode", "mind", "--runs", "1", "--seed", SEED,
                          "--rerun", "off", "--out", str(out))
    seen = read_until(proc, "sim-conductor pid=")
    pids = parse_pids(seen)
    killed_after = wait_for_decision(out / "logs" / "mec-arbiter-r2.log", 350)  # east decides from ~step 290 on
    os.kill(pids["mec-arbiter-r2"], signal.SIGKILL)
    rest, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, seen + rest
    assert "mec-arbiter-r2 exited" in rest and "restarting" in rest
    conductor_log = (out / "logs" / "sim-conductor.log").read_text()
    assert "holding the clock" in conductor_log, conductor_log
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["failed_agents"] == [], run
    records = _records(out)
    east = [r for r in records if r.mec_id == "mec-r2"]
    # the restarted east resumed its chain and kept deciding, and still saw the west's plans
    assert [r.seq for r in east] == list(range(len(east)))
    assert max(r.step for r in east) > killed_after
    decided_by = {r.request_id: r.mec_id for r in records}
    late = [r for r in east if r.step > 400]
    assert any(decided_by.get(p.request_id) == "mec-r1" for r in late for p in r.context), \
        "no west plan reached the restarted east"
    # the restarted east handed over what it recovered at once: neither side decided without the other's plans
    for name in ("r1", "r2"):
        assert "no boundary plans" not in (out / "logs" / f"mec-arbiter-{name}.log").read_text()
