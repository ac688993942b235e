"""Fixtures of the agent node tests: `python -m vehicle_agent` as a real subprocess, the test as conductor + arbiter."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from mindcavs_proto import (
    BSM,
    AckDecision,
    Control,
    IntentRequest,
    Keys,
    NackDecision,
    Plan,
    PlanDecision,
    RunInfo,
    Tick,
    ValidatorVerdict,
    decode,
    load_scenario,
)
from mindcavs_proto.bus import alive_instances, declare_liveliness, reply

DT_S = 0.1
VEHICLE_ID = "V1"


@dataclass
class AgentProcess:
    """A running vehicle-agent subprocess and its log."""

    proc: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, count: int = 1, timeout_s: float = 15.0) -> None:
        """Block until `text` shows up `count` times in the log (an event to wait for, not a timing assertion)."""
        deadline = time.monotonic() + timeout_s
        while self.log().count(text) < count:
            if time.monotonic() > deadline:
                raise AssertionError(f"{text!r} never appeared in the agent log:\n{self.log()}")
            time.sleep(0.05)


def stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError("vehicle-agent did not exit within 15 s of SIGTERM") from None
    return proc.returncode


@dataclass
class Bench:
    """The test's side of the wire: publishes ticks, collects controls, intents and queries, answers as the arbiter.

    The agent's broadcast intent copies and its controls come through ONE subscriber, so their arrival order is the
    agent's send order. Queries are collected apart: Zenoh does not order a get against a put across the router
    (measured here: ~25 % of gets arrive after a put sent later), which is why the protocol names request ids in
    the next tick's `requests_closed` instead of relying on arrival order.
    """

    session: zenoh.Session
    keys: Keys
    run: RunInfo
    events: queue.Queue = field(default_factory=queue.Queue)
    queries: dict = field(default_factory=dict)
    _queries_cond: threading.Condition = field(default_factory=threading.Condition)
    _handles: list = field(default_factory=list)
    _token: object | None = None

    def start(self, arbiter_alive: bool = True) -> None:
        # intent/V1 and control/V1: one subscriber on `<prefix>/*/V1` (a test-only pattern over the Keys layout)
        pattern = self.keys.control(VEHICLE_ID).replace("/control/", "/*/")
        self._handles.append(self.session.declare_subscriber(pattern, self._on_sample))
        self._handles.append(self.session.declare_queryable(self.keys.arbiter_request_all(), self._on_query))
        if arbiter_alive:
            self.arbiter_up()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self.keys.control(VEHICLE_ID):
            self.events.put(("control", decode(Control, sample.payload.to_bytes())))
        elif key == self.keys.intent(VEHICLE_ID):
            self.events.put(("intent", decode(IntentRequest, sample.payload.to_bytes())))

    def close(self) -> None:
        self.arbiter_down()
        for handle in self._handles:
            handle.undeclare()
        self._handles.clear()

    def arbiter_up(self) -> None:
        self._token = declare_liveliness(self.session, self.keys.alive("mec-arbiter", "fake"))

    def arbiter_down(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def _on_query(self, query: zenoh.Query) -> None:
        request = decode(IntentRequest, query.payload.to_bytes())
        with self._queries_cond:
            self.queries[request.request_id] = (request, query)
            self._queries_cond.notify_all()

    def query_for(self, request_id: str, timeout_s: float = 15.0) -> tuple[IntentRequest, zenoh.Query]:
        """The arbiter query carrying `request_id` (waits for it to arrive)."""
        with self._queries_cond:
            if not self._queries_cond.wait_for(lambda: request_id in self.queries, timeout=timeout_s):
                raise AssertionError(f"the arbiter never received {request_id}")
            return self.queries[request_id]

    # --- conductor --------------------------------------------------------------------------------------------

    def bsms(self, step: int, lanes: dict[str, int] | None = None) -> tuple[BSM, ...]:
        """Every scenario vehicle at constant speed in its start lane (or `lanes`) at `step`."""
        road = self.run.scenario.road
        out = []
        for v in self.run.scenario.vehicles:
            lane = (lanes or {}).get(v.vehicle_id, v.lane)
            out.append(BSM(
                vehicle_id=v.vehicle_id, step=step, sim_time_s=round(step * DT_S, 6),
                x_m=v.x_m + v.speed_mps * step * DT_S, y_m=(lane - 1) * road.lane_width_m, speed_mps=v.speed_mps,
                heading_rad=0.0, lane=lane,
            ))
        return tuple(out)

    def tick(self, step: int, requests_closed: tuple[str, ...] = (), final: bool = False, **kw) -> None:
        tick = Tick(
            run_id=self.run.run_id, step=step, sim_time_s=round(step * DT_S, 6), bsms=self.bsms(step, **kw),
            requests_closed=requests_closed, run=self.run if step == 0 else None, final=final,
        )
        self.session.put(self.keys.tick(), tick.model_dump_json())

    def next_event(self, timeout_s: float = 15.0):
        return self.events.get(timeout=timeout_s)

    def step(self, step: int, requests_closed: tuple[str, ...] = (), **kw):
        """Publish tick `step`; return (intent copies that arrived before the control, the control)."""
        self.tick(step, requests_closed, **kw)
        intents = []
        while True:
            kind, item = self.next_event()
            if kind == "intent":
                intents.append(item)
                continue
            if item.step == step:
                return intents, item

    def step_with_request(self, step: int, **kw):
        """Publish tick `step`, expect a request with its control: (request, query, control)."""
        intents, control = self.step(step, **kw)
        assert len(intents) == 1, f"step {step}: expected one intent sent before the control, got {intents}"
        assert control.request_id == intents[0].request_id
        request, query = self.query_for(control.request_id)
        assert request == intents[0]
        return request, query, control

    # --- arbiter ----------------------------------------------------------------------------------------------

    def answer(self, query: zenoh.Query, request: IntentRequest, kind: str, *, decided_step: int, effective_step: int,
               plan: Plan | None = None, latency_s: float = 0.335) -> None:
        common = dict(
            request_id=request.request_id, run_id=request.run_id, vehicle_id=request.vehicle_id, mec_id="fake",
            decided_step=decided_step, effective_step=effective_step, modelled_latency_s=latency_s,
            rationale="test", reasoner="test",
        )
        if kind == "ACK":
            decision = AckDecision(verdict=ValidatorVerdict(ok=True), approved_plan=request.plan, **common)
        elif kind == "PLAN":
            decision = PlanDecision(verdict=ValidatorVerdict(ok=True), approved_plan=plan, **common)
        else:
            decision = NackDecision(verdict=ValidatorVerdict(ok=False, reasons=("conflict",)), **common)
        reply(query, decision)
        query.drop()  # the final: with the default consolidation the get sees replies only once the query ends


def start_agent(settings, log_path: Path, **env: str) -> subprocess.Popen:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("AGENT_")}
    environ.update(
        AGENT_ZENOH_CONNECT=settings.zenoh_connect, AGENT_REGION=settings.region, AGENT_VEHICLE_ID=VEHICLE_ID,
        AGENT_REPLY_WAIT_WALL_S="0.5", PYTHONUNBUFFERED="1", **env,
    )
    with log_path.open("wb") as log:
        return subprocess.Popen([sys.executable, "-m", "vehicle_agent"], env=environ, stdout=log,
                                stderr=subprocess.STDOUT)


def wait_alive(session, keys: Keys, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    key = keys.alive("vehicle-agent", VEHICLE_ID)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"vehicle-agent exited early with status {proc.returncode}")
        if key in alive_instances(session, key, timeout_s=0.5):
            return
        time.sleep(0.1)
    raise AssertionError(f"no liveliness token {key} within {timeout_s} s")


@pytest.fixture
def agent(zenoh_settings, zenoh_session, tmp_path, request) -> Iterator[AgentProcess]:
    """The agent for V1 (extra env via `@pytest.mark.parametrize("agent", [{...}], indirect=True)`)."""
    env = getattr(request, "param", {}) or {}
    log_path = tmp_path / "vehicle-agent.log"
    proc = start_agent(zenoh_settings, log_path, **env)
    try:
        wait_alive(zenoh_session, Keys(zenoh_settings.region), proc)
        yield AgentProcess(proc, log_path)
    finally:
        stop(proc)


def make_run(mode: str = "mind", seed: int = 7, scenario: str = "S1") -> RunInfo:
    return RunInfo(run_id=f"it-{scenario}-{mode}-s{seed}", scenario=load_scenario(scenario), mode=mode, seed=seed)


@pytest.fixture
def bench_factory(zenoh_session, zenoh_settings):
    """`bench_factory(run, arbiter_alive=True)` -> a started Bench; all are closed after the test."""
    made: list[Bench] = []

    def make(run: RunInfo, arbiter_alive: bool = True) -> Bench:
        bench = Bench(zenoh_session, Keys(zenoh_settings.region), run)
        bench.start(arbiter_alive)
        made.append(bench)
        return bench

    yield make
    for bench in made:
        bench.close()
