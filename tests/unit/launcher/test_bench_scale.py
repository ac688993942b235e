"""`mindcavs bench scale`'s pure parts: the figures from a run's results and its /proc samples, and its options."""

from __future__ import annotations

import os

import pytest
from typer.testing import CliRunner

from mindcavs.cli import app
from mindcavs.commands.bench_scale import Sample, descendants, run_cpu_s, service_of, summarize, tick_bytes
from mindcavs.traffic import TrafficParams, generate

RUN = {"mode": "mind", "steps": 300, "wall_time_s": 15.0, "completed": True, "decisions": {"ACK": 3, "PLAN": 6,
       "NACK": 1}, "goal_reach_rate": 1.0, "crashed_vehicles": 0}


def test_the_run_costs_what_every_process_spent_after_the_conductor_started():
    samples = [
        Sample(500.0, 300.0, {1: 4.0, 2: 3.0}),  # services starting up: not the run's cost
        Sample(700.0, 420.0, {1: 5.0, 2: 3.5, 3: 1.0}, running=True),
        Sample(650.0, 400.0, {1: 9.0, 2: 6.0}, running=True),  # pid 3 (the conductor) exited after its last sample
    ]
    assert run_cpu_s(samples) == pytest.approx((9.0 - 4.0) + (6.0 - 3.0) + 1.0)
    figures = summarize(10, RUN, 0.1, samples, tick_bytes=2048)
    assert figures["realtime_factor"] == pytest.approx(30.0 / 15.0)
    assert figures["rss_mb_total"] == 700.0 and figures["rss_mb_per_vehicle"] == 70.0
    assert figures["pss_mb_total"] == 420.0
    assert figures["cpu_ms_per_vehicle_step"] == pytest.approx(1000.0 * 9.0 / (10 * 300), abs=1e-3)
    assert figures["arbiter_decisions"] == 10 and figures["arbiter_decisions_per_s"] == pytest.approx(10 / 15.0, 0.1)


def test_the_runs_cpu_is_told_apart_by_service():
    samples = [
        Sample(500.0, 300.0, {1: 4.0, 2: 3.0}, service_by_pid={1: "vehicle-agent", 2: "mec-arbiter"}),
        Sample(700.0, 420.0, {1: 5.0, 2: 3.5, 3: 1.0}, running=True,
               service_by_pid={1: "vehicle-agent", 2: "mec-arbiter", 3: "sim-conductor"}),
        Sample(650.0, 400.0, {1: 9.0, 2: 6.0}, running=True, service_by_pid={1: "vehicle-agent", 2: "other"}),
    ]
    by_service = summarize(10, RUN, 0.1, samples, tick_bytes=2048)["cpu_s_by_service"]
    assert by_service == {"mec-arbiter": 3.0, "sim-conductor": 1.0, "vehicle-agent": 5.0}
    assert sum(by_service.values()) == pytest.approx(run_cpu_s(samples))


def test_no_conductor_seen_means_no_run_cost_rather_than_the_launchs():
    assert run_cpu_s([Sample(100.0, 80.0, {1: 3.0})]) == 0.0


def test_the_tick_grows_with_the_fleet_one_bsm_per_vehicle():
    small, large = (tick_bytes(generate(TrafficParams(vehicles=n, seed=1))) for n in (10, 40))
    per_vehicle = (large - small) / 30
    assert 100 < per_vehicle < 400  # one BSM's JSON


def test_descendants_finds_this_process_children():
    import subprocess

    child = subprocess.Popen(["sleep", "5"])
    try:
        assert child.pid in descendants(os.getpid())
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize(("option", "value"), [("--vehicles", "10,x"), ("--vehicles", "0"), ("--modes", "warp")])
def test_bad_options_are_refused_with_a_message(option, value):
    result = CliRunner().invoke(app, ["bench", "scale", option, value])
    assert result.exit_code == 2 and option in result.output, result.output


def test_memory_is_told_apart_by_service_each_at_its_own_peak():
    samples = [
        Sample(300.0, 200.0, {}, rss_mb_by_service={"mec-arbiter": 100.0, "vehicle-agent": 200.0}),
        Sample(450.0, 300.0, {}, running=True, rss_mb_by_service={"mec-arbiter": 250.0, "vehicle-agent": 200.0}),
        Sample(400.0, 300.0, {}, running=True, rss_mb_by_service={"mec-arbiter": 150.0, "vehicle-agent": 250.0}),
    ]
    figures = summarize(10, RUN, 0.1, samples, tick_bytes=2048)
    assert figures["rss_mb_peak_by_service"] == {"mec-arbiter": 250.0, "vehicle-agent": 250.0}
    assert figures["rss_mb_total"] == 450.0


@pytest.mark.parametrize(
    ("cmdline", "service"),
    [
        (b"/venv/bin/python\x00-m\x00sim_conductor\x00--run", "sim-conductor"),
        (b"/venv/bin/vehicle-agent\x00--vehicles\x00V1,V2", "vehicle-agent"),
        (b"python\x00-m\x00mec_arbiter", "mec-arbiter"),
        (b"python3\x00-m\x00mindcavs.router\x00--listen", "zenoh-router"),
        (b"/usr/bin/sleep\x005", "other"),
    ],
)
def test_a_process_is_known_by_its_command_line(cmdline: bytes, service: str):
    assert service_of(cmdline) == service


def test_per_region_counts_each_mecs_answered_requests_and_its_p99(tmp_path):
    import json
    import sqlite3

    from mindcavs.commands.bench_scale import per_region

    db = sqlite3.connect(tmp_path / "audit.sqlite")
    db.execute("CREATE TABLE audit_records (mec_id TEXT, body TEXT)")
    rows = [("mec-r1", {"arbitration_latency_ms": float(ms)}) for ms in range(1, 101)]
    rows += [("mec-r2", {"arbitration_latency_ms": 2.0}), ("mec-r2", {"arbitration_latency_ms": 9.0,
                                                                       "caused_by": {"request_id": "x"}})]
    db.executemany("INSERT INTO audit_records VALUES (?, ?)", [(m, json.dumps(b)) for m, b in rows])
    db.commit()
    db.close()
    figures = per_region(tmp_path / "audit.sqlite", wall_s=10.0)
    assert figures["mec-r1"] == {"decisions": 100, "decisions_per_s": 10.0, "arbitration_p99_ms": 100.0}
    assert figures["mec-r2"] == {"decisions": 1, "decisions_per_s": 0.1, "arbitration_p99_ms": 2.0}  # no yielder
    assert per_region(tmp_path / "missing.sqlite", 1.0) == {}
