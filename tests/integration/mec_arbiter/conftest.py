"""Fixtures of the arbiter node tests: `python -m mec_arbiter` as a real subprocess on the test router."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import pytest
from mindcavs_proto import (
    BSM,
    AuditRecord,
    Decision,
    Intent,
    IntentRequest,
    Keys,
    Observation,
    Plan,
    PlanPrimitive,
    RunInfo,
    SceneGrid,
    Tick,
    load_scenario,
)
from mindcavs_proto.bus import UNSIGNED, alive_instances, publish, query_async, subscribe
from mindcavs_proto.settings import ZenohSettings

MEC_ID = "mec-test"
DT_S = 0.1


@dataclass
class ArbiterProcess:
    """A running arbiter subprocess, its keys, and everything it published on its audit key."""

    proc: subprocess.Popen
    keys: Keys
    mec_id: str
    audit: queue.Queue
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def start_arbiter(
    settings: ZenohSettings, log_path: Path, command: tuple[str, ...] = ("-m", "mec_arbiter"), **env: str
) -> subprocess.Popen:
    """The arbiter process (`command`: what follows the interpreter), logging to `log_path`."""
    environ = {k: v for k, v in os.environ.items() if not k.startswith("ARBITER_")}
    environ.update(
        ARBITER_ZENOH_CONNECT=settings.zenoh_connect,
        ARBITER_REGION=settings.region,
        ARBITER_MEC_ID=MEC_ID,
        ARBITER_LOG_LEVEL="DEBUG",
        PYTHONUNBUFFERED="1",
        **env,
    )
    with log_path.open("wb") as log:
        return subprocess.Popen(
            [sys.executable, *command], env=environ, stdout=log, stderr=subprocess.STDOUT
        )


def wait_alive(session, keys: Keys, mec_id: str, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    key = keys.alive("mec-arbiter", mec_id)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"mec-arbiter exited early with status {proc.returncode}")
        if key in alive_instances(session, key, timeout_s=0.5):
            return
        time.sleep(0.1)
    raise AssertionError(f"no liveliness token {key} within {timeout_s} s")


def wait_gone(session, keys: Keys, mec_id: str, timeout_s: float = 20.0) -> None:
    """Until the liveliness token of a killed arbiter is gone (the router notices a dead session a bit later)."""
    key = keys.alive("mec-arbiter", mec_id)
    deadline = time.monotonic() + timeout_s
    while key in alive_instances(session, key, timeout_s=0.5):
        if time.monotonic() > deadline:
            raise AssertionError(f"the liveliness token {key} of a dead arbiter is still there after {timeout_s} s")
        time.sleep(0.05)


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@pytest.fixture
def arbiter_process(zenoh_settings, zenoh_session, tmp_path, request) -> Iterator[ArbiterProcess]:
    """Start the arbiter (extra env from `@pytest.mark.parametrize("arbiter_env", ...)` if any), wait for its token."""
    env = getattr(request, "param", {}) or {}
    keys = Keys(zenoh_settings.region)
    audit: queue.Queue = queue.Queue()
    subscriber = subscribe(zenoh_session, keys.audit(MEC_ID), AuditRecord, lambda record, _key: audit.put(record))
    log_path = tmp_path / "mec-arbiter.log"
    proc = start_arbiter(zenoh_settings, log_path, **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        yield ArbiterProcess(proc, keys, MEC_ID, audit, log_path)
    finally:
        stop(proc)
        subscriber.undeclare()


def scenario_bsms(run: RunInfo, step: int) -> tuple[BSM, ...]:
    """Every vehicle of the run's scenario at constant speed, at `step`."""
    return tuple(
        BSM(
            vehicle_id=v.vehicle_id,
            step=step,
            sim_time_s=round(step * DT_S, 9),
            x_m=v.x_m + v.speed_mps * step * DT_S,
            y_m=(v.lane - 1) * run.scenario.road.lane_width_m,
            speed_mps=v.speed_mps,
            heading_rad=0.0,
            lane=v.lane,
        )
        for v in run.scenario.vehicles
    )


def make_tick(run: RunInfo, step: int, requests_closed: tuple[str, ...] = (), first: bool = False, **kw) -> Tick:
    return Tick(
        run_id=run.run_id,
        step=step,
        sim_time_s=round(step * DT_S, 9),
        bsms=scenario_bsms(run, step),
        requests_closed=requests_closed,
        run=run if first else None,
        **kw,
    )


@pytest.fixture
def s1_run() -> RunInfo:
    return RunInfo(run_id="it-run-1", scenario=load_scenario("S1"), mode="mind", seed=11)


@pytest.fixture
def spaced_run() -> RunInfo:
    """S1 with V2 46 m behind V1 instead of 6 m: V1's direct lane changes are safe as proposed (ACK)."""
    spec = load_scenario("S1")
    vehicles = tuple(v.model_copy(update={"x_m": 10.0}) if v.vehicle_id == "V2" else v for v in spec.vehicles)
    return RunInfo(
        run_id="it-run-spaced", scenario=spec.model_copy(update={"vehicles": vehicles}), mode="mind", seed=11
    )


def make_request(
    run: RunInfo,
    vehicle_id: str,
    lanes: tuple[int, ...],
    step: int = 0,
    request_id: str | None = None,
    speed_mps: float | None = None,
    **kw,
) -> IntentRequest:
    """A request of a scenario vehicle to go through `lanes`, one 2.5 s primitive each (default: at its speed)."""
    (state,) = [b for b in scenario_bsms(run, step) if b.vehicle_id == vehicle_id]
    speed_mps = state.speed_mps if speed_mps is None else speed_mps
    primitives = tuple(PlanPrimitive(target_lane=lane, speed_mps=speed_mps, hold_s=2.5) for lane in lanes)
    return IntentRequest(
        request_id=request_id or f"{vehicle_id}-{step}",
        run_id=kw.pop("run_id", run.run_id),
        vehicle_id=vehicle_id,
        step=step,
        sim_time_s=state.sim_time_s,
        intent=Intent(goal="keep lane", maneuver="multi_lane_change", horizon_s=2.5 * len(lanes)),
        plan=Plan(primitives=primitives),
        observation=Observation(
            vehicle_id=vehicle_id,
            step=step,
            sim_time_s=state.sim_time_s,
            x_m=state.x_m,
            y_m=state.y_m,
            heading_rad=0.0,
            speed_mps=state.speed_mps,
            lane=state.lane,
            scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....E....",) * 4),
        ),
        **kw,
    )


class Replies:
    """Collects `bus.query_async` answers by request id."""

    def __init__(self) -> None:
        self._queue: queue.Queue = queue.Queue()

    def send(self, session, keys: Keys, request: IntentRequest, timeout_s: float = 15.0, signed=UNSIGNED) -> None:
        query_async(
            session,
            keys.arbiter_request(request.vehicle_id),
            request,
            Decision,
            timeout_s,
            lambda message, error: self._queue.put((request.request_id, message, error)),
            signed=signed,
        )

    def get(self, timeout_s: float = 15.0):
        """(request_id, decision or None, QueryError or None) of the next answer."""
        return self._queue.get(timeout=timeout_s)


def ask(session, keys: Keys, run: RunInfo, request: IntentRequest, first: bool = False):
    """One request decided alone: the tick opening its step (with the run if `first`), the request, the tick
    closing the step; returns (decision, error) as the vehicle received them."""
    publish(session, keys.tick(), make_tick(run, request.step, first=first))
    replies = Replies()
    replies.send(session, keys, request)
    publish(session, keys.tick(), make_tick(run, request.step + 1, requests_closed=(request.request_id,)))
    _, decision, error = replies.get()
    return decision, error


@pytest.fixture
def wire() -> SimpleNamespace:
    """Helpers for the tests: `wire.tick(...)`, `wire.request(...)`, `wire.Replies()`, `wire.ask(...)`,
    `wire.stop(proc)`."""
    return SimpleNamespace(tick=make_tick, request=make_request, Replies=Replies, ask=ask, stop=stop)
