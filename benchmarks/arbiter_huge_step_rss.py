"""RSS of a real arbiter process before and after one schema-valid request with step 10**7 (prints JSON).

    .venv/bin/python benchmarks/arbiter_huge_step_rss.py [--wait-s 120]

Starts a Zenoh router (zenoh-python) and `python -m mec_arbiter` on it, opens S1, has one ordinary request
decided (warm-up), then sends V1's request with `step = 10**7` and a tick that lists it (what a compromised
agent whose control names the request gets). It samples the arbiter's RSS until the answer comes or `--wait-s`
passes. Run it with PYTHONPATH pointing at another checkout's `proto/src:services/mec-arbiter/src` to measure
that code instead.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from mindcavs_proto import (
    Intent,
    IntentRequest,
    Keys,
    Observation,
    Plan,
    PlanPrimitive,
    RunInfo,
    SceneGrid,
    Tick,
    bus,
    load_scenario,
)
from mindcavs_proto.settings import ZenohSettings

HUGE_STEP = 10**7


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        return next(int(line.split()[1]) / 1024.0 for line in fh if line.startswith("VmRSS:"))


def _tick(run: RunInfo, step: int, closed: tuple[str, ...] = ()) -> Tick:
    from mindcavs_proto import BSM

    bsms = tuple(
        BSM(vehicle_id=v.vehicle_id, step=step, sim_time_s=round(step * 0.1, 9), x_m=v.x_m + v.speed_mps * step * 0.1,
            y_m=(v.lane - 1) * 4.0, speed_mps=v.speed_mps, heading_rad=0.0, lane=v.lane)
        for v in run.scenario.vehicles
    )
    return Tick(run_id=run.run_id, step=step, sim_time_s=round(step * 0.1, 9), bsms=bsms, requests_closed=closed,
                run=run if step == 0 else None)


def _request(run: RunInfo, request_id: str, step: int) -> IntentRequest:
    v1 = run.scenario.vehicle("V1")
    return IntentRequest(
        request_id=request_id, run_id=run.run_id, vehicle_id="V1", step=step, sim_time_s=0.0,
        intent=Intent(goal="keep lane", maneuver="lane_change_right", horizon_s=2.5),
        plan=Plan(primitives=(PlanPrimitive(target_lane=v1.lane + 1, speed_mps=v1.speed_mps, hold_s=2.5),)),
        observation=Observation(
            vehicle_id="V1", step=0, sim_time_s=0.0, x_m=v1.x_m, y_m=(v1.lane - 1) * 4.0, heading_rad=0.0,
            speed_mps=v1.speed_mps, lane=v1.lane,
            scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....E....",) * 4),
        ),
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--wait-s", type=float, default=120.0, help="how long to sample RSS for the answer")
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{_port()}"
    router = bus.open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=endpoint))
    session = bus.open_session(ZenohSettings(zenoh_connect=endpoint, region="rss"))
    keys = Keys("rss")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARBITER_")}
    env.update(ARBITER_ZENOH_CONNECT=endpoint, ARBITER_REGION="rss", ARBITER_MEC_ID="mec-rss")
    log = tempfile.NamedTemporaryFile(prefix="arbiter-rss-", suffix=".log", delete=False)
    proc = subprocess.Popen([sys.executable, "-m", "mec_arbiter"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not bus.alive_instances(session, keys.alive("mec-arbiter", "mec-rss"), timeout_s=0.5):
            assert time.monotonic() < deadline and proc.poll() is None, Path(log.name).read_text()
        spec = load_scenario("S1")
        vehicles = tuple(v.model_copy(update={"x_m": 10.0}) if v.vehicle_id == "V2" else v for v in spec.vehicles)
        run = RunInfo(run_id="rss-run", scenario=spec.model_copy(update={"vehicles": vehicles}), mode="mind", seed=1)
        from mindcavs_proto import Decision

        bus.publish(session, keys.tick(), _tick(run, 0))
        answers: dict[str, object] = {}
        done = threading.Event()

        def ask(request: IntentRequest, payload: bytes | None = None) -> None:
            def on_reply(message, error):
                answers[request.request_id] = message if message is not None else str(error)
                done.set()

            bus.query_async(session, keys.arbiter_request("V1"), request, Decision, args.wait_s, on_reply)

        warm = _request(run, "warm", 0)
        ask(warm)
        bus.publish(session, keys.tick(), _tick(run, 1, ("warm",)))
        done.wait(30)
        done.clear()
        time.sleep(1.0)
        before = _rss_mb(proc.pid)
        ask(_request(run, "huge", HUGE_STEP))
        bus.publish(session, keys.tick(), _tick(run, 2, ("huge",)))
        peak, started = before, time.monotonic()
        while not done.is_set() and time.monotonic() - started < args.wait_s and proc.poll() is None:
            peak = max(peak, _rss_mb(proc.pid))
            done.wait(0.05)
        answered_s = time.monotonic() - started
        after = _rss_mb(proc.pid) if proc.poll() is None else None
        answer = answers.get("huge")
        print(json.dumps({
            "rss_before_mb": round(before, 1), "rss_peak_mb": round(peak, 1),
            "rss_after_mb": None if after is None else round(after, 1),
            "answered": "huge" in answers, "answer_s": round(answered_s, 2),
            "answer": getattr(answer, "kind", answer if isinstance(answer, str) else None),
        }))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        session.close()
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
