"""`mindcavs bench arbiter`: arbitration compute, Zenoh round trip and throughput of the MEC arbiter.

This benchmark composes services: it imports `mec_arbiter` to time one arbitration in-process, and it
starts a real Zenoh router (`python -m mindcavs.router`) and the arbiter (`python -m mec_arbiter`) as
subprocesses for the round trip and throughput, playing conductor and vehicles itself. Every process it
starts is stopped before it returns (and dies with it, via PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ._bench import attach, machine

SPEED_MPS = 11.1111
COMPUTE_PLANS = (10, 50, 200)
ROUNDTRIP_VEHICLES = (1, 50)
THROUGHPUT_VEHICLES = 200  # keep-lane requests per back-to-back batch
THROUGHPUT_STAGE = f"throughput: batches of {THROUGHPUT_VEHICLES}"


def _percentiles(samples_ms: list[float]) -> dict[str, float]:
    a = np.asarray(samples_ms)
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4)}


# --- compute: one arbitration in-process -------------------------------------------------------------


def _scenario(n_vehicles: int, spacing_m: float = 40.0):
    from mindcavs_proto import ScenarioSpec

    vehicles = [
        {
            "vehicle_id": f"V{i}",
            "lane": 1 + i % 4,
            "x_m": 20.0 + spacing_m * (i // 4) + 7.0 * (i % 4),
            "speed_mps": SPEED_MPS,
            "goal": "keep lane",
        }
        for i in range(n_vehicles)
    ]
    return ScenarioSpec.model_validate(
        {
            "name": f"bench-{n_vehicles}",
            "road": {"lanes_count": 4, "length_m": 20_000.0},
            "vehicles": vehicles,
            "timeout_s": 600.0,
        }
    )


def _request(vehicle_id: str, lane: int, x_m: float, lanes: list[int], step: int, run_id: str, request_id: str):
    from mindcavs_proto import Intent, IntentRequest, Observation, Plan, PlanPrimitive, SceneGrid

    prims = [PlanPrimitive(target_lane=ln, speed_mps=SPEED_MPS, hold_s=2.5) for ln in lanes]
    prims.append(PlanPrimitive(target_lane=lanes[-1] if lanes else lane, speed_mps=SPEED_MPS, hold_s=2.0))
    plan = Plan(primitives=tuple(prims))
    t = round(step * 0.1, 9)
    return IntentRequest(
        request_id=request_id,
        run_id=run_id,
        vehicle_id=vehicle_id,
        step=step,
        sim_time_s=t,
        intent=Intent(goal="keep lane", maneuver="multi_lane_change", horizon_s=plan.duration_s),
        plan=plan,
        observation=Observation(
            vehicle_id=vehicle_id,
            step=step,
            sim_time_s=t,
            x_m=x_m,
            y_m=(lane - 1) * 4.0,
            heading_rad=0.0,
            speed_mps=SPEED_MPS,
            lane=lane,
            scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....",) * 4),
        ),
    )


def bench_compute(
    n_plans: int, samples: int, seed: int = 0, raw: dict[str, list[float]] | None = None, tick: Any = None
) -> dict[str, Any]:
    """p50/p99 of one full arbitration (validator + priority + revision) against `n_plans` active plans.

    D holds `n_plans` vehicles on a 4-lane road (40 m apart per lane), each with an approved plan that
    keeps its lane or changes one lane; the requester is a new vehicle among them asking for a direct
    1-3 lane change at its speed, so the outcomes mix ACK, PLAN (revision search) and NACK.
    """
    from mec_arbiter.domain import ArbiterLimits, RulesReasoner
    from mec_arbiter.service import ArbiterService
    from mindcavs_proto import BSM, ActivePlan, Plan, PlanPrimitive, RunInfo, Tick

    spec = _scenario(n_plans)
    run = RunInfo(run_id=f"bench-compute-{n_plans}", scenario=spec, mode="mind", seed=seed)
    arb = ArbiterService("bench", RulesReasoner(), ArbiterLimits(), "bench", keep_replay=False)
    arb.start_run(run)
    rng = np.random.default_rng(seed)
    bsms = [
        BSM(
            vehicle_id=v.vehicle_id,
            step=1,
            sim_time_s=0.1,
            x_m=v.x_m,
            y_m=(v.lane - 1) * 4.0,
            speed_mps=v.speed_mps,
            heading_rad=0.0,
            lane=v.lane,
        )
        for v in spec.vehicles
    ]
    arb.on_tick(Tick(run_id=run.run_id, step=1, sim_time_s=0.1, bsms=tuple(bsms)))
    for v in spec.vehicles:
        target = int(np.clip(v.lane + rng.choice([-1, 0, 0, 1]), 1, 4))
        plan = Plan(
            primitives=(
                PlanPrimitive(target_lane=target, speed_mps=SPEED_MPS, hold_s=2.5),
                PlanPrimitive(target_lane=target, speed_mps=SPEED_MPS, hold_s=5.0),
            )
        )
        active = ActivePlan(
            vehicle_id=v.vehicle_id,
            request_id=f"{v.vehicle_id}-0",
            plan=plan,
            start_step=1,
            start_sim_time_s=0.1,
            start_x_m=v.x_m,
            start_lane=v.lane,
            start_speed_mps=v.speed_mps,
        )
        arb.restore(active, end_step=1 + 75)
    x_max = max(v.x_m for v in spec.vehicles)
    times_ms: list[float] = []
    cpu_ms: list[float] = []
    kinds: dict[str, int] = {"ACK": 0, "PLAN": 0, "NACK": 0}
    by_kind: dict[str, list[float]] = {"ACK": [], "PLAN": [], "NACK": []}
    for i in range(samples):
        lane = int(rng.integers(1, 5))
        goal = int(rng.integers(1, 5))
        if goal == lane:
            goal = lane % 4 + 1
        step = 1 if goal > lane else -1
        lanes = list(range(lane + step, goal + step, step))
        x = float(rng.uniform(20.0, x_max))
        req = _request("R", lane, x, lanes, 0, run.run_id, f"R-{i}")
        started, cpu_started = time.perf_counter(), time.thread_time()
        (outcome,) = list(arb.decide_iter([req], decided_step=1))
        times_ms.append((time.perf_counter() - started) * 1000.0)
        cpu_ms.append((time.thread_time() - cpu_started) * 1000.0)
        kinds[outcome.kind] += 1
        by_kind[outcome.kind].append(times_ms[-1])
        arb.db.drop_vehicle("R")
        if tick is not None:
            tick()
    if raw is not None:
        raw[f"plans_{n_plans}"] = cpu_ms
    cpu = _percentiles(cpu_ms)
    # CPU time of the deciding thread: what one arbitration costs when the machine is busy with other work
    return {
        **_percentiles(times_ms),
        "cpu_p50_ms": cpu["p50_ms"],
        "cpu_p99_ms": cpu["p99_ms"],
        "samples": samples,
        "kinds": kinds,
        "by_kind": {k: _percentiles(v) for k, v in by_kind.items() if v},
    }


# --- round trip and throughput over Zenoh ----------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _bench_key_set(folder: Path, subjects: list[str]) -> tuple[Any, dict[str, Any]]:
    """A key set for the benchmark's MEC ("bench") and `subjects` (vehicles, "sim-conductor"): the MEC's files, and
    an Identity per participant, the MEC included, signing as itself and checking against one shared bundle."""
    from mindcavs_proto.security import (
        Identity,
        Participant,
        Role,
        identity_files,
        issue_deployment,
        load_signer,
        load_verifier,
    )

    role = {"sim-conductor": Role.CONDUCTOR}
    issue_deployment(folder, [Participant("bench", Role.MEC),
                              *(Participant(s, role.get(s, Role.VEHICLE)) for s in subjects)])
    mine = identity_files(folder, "bench")
    verifier = load_verifier(mine.trust_bundle)
    identities = {}
    for subject in ("bench", *subjects):
        files = identity_files(folder, subject)
        identities[subject] = Identity(load_signer(files.key_file, files.cert_file), verifier)
    return mine, identities


class _Stack:
    """A router and an arbiter as subprocesses, plus a client session (the conductor and the vehicles)."""

    def __init__(self, workdir: Path, *, secure: bool = False, vehicles: int = THROUGHPUT_VEHICLES) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.workdir = workdir
        self.procs: list[subprocess.Popen] = []
        self.session = None
        self.secure = secure
        self.vehicles = vehicles
        self.identities: dict[str, Any] = {}  # participant id -> Identity, when secure
        self.trust_bundle: Path | None = None

    def identity(self, subject: str) -> Any:
        """Who this client signs as (a vehicle, or the conductor for ticks); OPEN when not secure."""
        from mindcavs_proto.security import OPEN

        return self.identities.get(subject, OPEN)

    def _issue_keys(self, env: dict[str, str]) -> None:
        """A key set for the arbiter, the conductor and every vehicle; the arbiter gets its files in `env`."""
        mine, self.identities = _bench_key_set(self.workdir / "keys",
                                               ["sim-conductor", *(f"V{i}" for i in range(self.vehicles))])
        env.update(ARBITER_KEY_FILE=str(mine.key_file), ARBITER_CERT_FILE=str(mine.cert_file),
                   ARBITER_TRUST_BUNDLE=str(mine.trust_bundle))
        self.trust_bundle = mine.trust_bundle

    def __enter__(self) -> _Stack:
        try:
            return self._start()
        except BaseException:
            self.__exit__()
            raise

    def _start(self) -> _Stack:
        from mindcavs_proto import Keys
        from mindcavs_proto.bus import alive_instances, open_session
        from mindcavs_proto.settings import ZenohSettings

        env = {k: v for k, v in os.environ.items() if not k.startswith("ARBITER_")}
        router = self._spawn([sys.executable, "-m", "mindcavs.router", "--listen", self.endpoint], env, "router.log")
        deadline = time.monotonic() + 30.0
        while self.session is None:
            try:
                self.session = open_session(ZenohSettings(zenoh_connect=self.endpoint, region="bench"))
            except Exception:
                if router.poll() is not None or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.keys = Keys("bench")
        env.update(
            ARBITER_ZENOH_CONNECT=self.endpoint,
            ARBITER_REGION="bench",
            ARBITER_MEC_ID="bench",
            ARBITER_STATE_DIR=str(self.workdir / "state"),
            ARBITER_LOG_LEVEL="WARNING",
        )
        if self.secure:
            self._issue_keys(env)
        arbiter = self._spawn([sys.executable, "-m", "mec_arbiter"], env, "arbiter.log")
        key = self.keys.alive("mec-arbiter", "bench")
        deadline = time.monotonic() + 30.0
        while key not in alive_instances(self.session, key, timeout_s=0.5):
            if arbiter.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"mec-arbiter did not come up: {(self.workdir / 'arbiter.log').read_text()[-2000:]}")
            time.sleep(0.1)
        return self

    def _spawn(self, cmd: list[str], env: dict[str, str], log_name: str) -> subprocess.Popen:
        with (self.workdir / log_name).open("wb") as log:
            proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        self.procs.append(proc)
        return proc

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _tick(spec: Any, run: Any, k: int, closed: tuple[str, ...] = ()) -> Any:
    """Tick(k) of the lockstep workload: every vehicle of `spec` in its lane at SPEED_MPS, `closed` listed."""
    from mindcavs_proto import BSM, Tick

    bsms = tuple(
        BSM(
            vehicle_id=v.vehicle_id,
            step=k,
            sim_time_s=round(k * 0.1, 9),
            x_m=v.x_m + SPEED_MPS * k * 0.1,
            y_m=(v.lane - 1) * 4.0,
            speed_mps=SPEED_MPS,
            heading_rad=0.0,
            lane=v.lane,
        )
        for v in spec.vehicles
    )
    return Tick(
        run_id=run.run_id,
        step=k,
        sim_time_s=round(k * 0.1, 9),
        bsms=bsms,
        requests_closed=closed,
        run=run if k == 0 else None,
    )


def _keep_lane_requests(spec: Any, run: Any, k: int) -> list[Any]:
    """Every vehicle's keep-lane request of step k (what the round trips and the throughput send)."""
    return [
        _request(v.vehicle_id, v.lane, v.x_m + SPEED_MPS * k * 0.1, [], k, run.run_id, f"{v.vehicle_id}:{k}")
        for v in spec.vehicles
    ]


def bench_worker(n_vehicles: int, batches: int) -> dict[str, Any]:
    """The throughput workload decided in this process: what the arbiter's worker costs with no transport.

    The same batches the throughput sends over Zenoh (`n_vehicles` keep-lane requests per step, 60 m
    apart), given straight to one `Arbiter`: `decide_ms` is `decide_iter` per decision and `seal_ms` the
    audit seal and stored form (`seal_encoded`), both mean wall time. What the node adds on top (request
    decoding on Zenoh threads, replies, the journal, the spool, publishing) is the gap between
    `decisions_per_s` here and `throughput_decisions_per_s` over Zenoh.
    """
    from mec_arbiter.domain import ArbiterLimits, RulesReasoner
    from mec_arbiter.service import ArbiterService
    from mindcavs_proto import RunInfo

    spec = _scenario(n_vehicles, spacing_m=60.0)
    run = RunInfo(run_id="bench-worker", scenario=spec, mode="mind", seed=0)
    arb = ArbiterService("bench", RulesReasoner(), ArbiterLimits(), "bench")
    arb.start_run(run)
    arb.on_tick(_tick(spec, run, 0))
    decide_s = seal_s = 0.0
    decisions = 0
    for k in range(batches):
        requests = _keep_lane_requests(spec, run, k)
        arb.on_tick(_tick(spec, run, k + 1, tuple(r.request_id for r in requests)))
        started = time.perf_counter()
        outcomes = list(arb.decide_iter(requests, decided_step=k + 1))
        decided = time.perf_counter()
        for outcome in outcomes:
            arb.seal_encoded(outcome)
        decide_s += decided - started
        seal_s += time.perf_counter() - decided
        decisions += len(outcomes)
    decide_ms, seal_ms = decide_s * 1000.0 / decisions, seal_s * 1000.0 / decisions
    return {
        "decisions": decisions,
        "decide_ms": round(decide_ms, 4),
        "seal_ms": round(seal_ms, 4),
        "decisions_per_s": round(1000.0 / (decide_ms + seal_ms), 1),
    }


def _drive(
    stack: _Stack, n_vehicles: int, steps: int, period_s: float | None, run_suffix: str
) -> tuple[list[float], float]:
    """Play `steps` lockstep steps with `n_vehicles` each sending one request per step.

    Per step: every vehicle sends its request (an async `get`), then the tick closing the step is
    published; the latency of a request is its `get` to its decision. With `period_s` the steps are paced
    (10 Hz), without it they run back to back. Returns the latencies and the wall time of the whole run.
    """
    from mindcavs_proto import Decision, RunInfo
    from mindcavs_proto.bus import Signed, publish, query_async

    spec = _scenario(n_vehicles, spacing_m=60.0)
    run = RunInfo(run_id=f"bench-{run_suffix}", scenario=spec, mode="mind", seed=0)
    conductor = stack.identity("sim-conductor")
    publish(stack.session, stack.keys.tick(), _tick(spec, run, 0), identity=conductor, kind="tick")
    time.sleep(0.3)  # let the arbiter take the run
    latencies: list[float] = []
    lock = threading.Lock()
    done = threading.Semaphore(0)
    started = time.perf_counter()
    for k in range(steps):
        step_start = time.perf_counter()
        ids = []
        for v, req in zip(spec.vehicles, _keep_lane_requests(spec, run, k), strict=True):
            ids.append(req.request_id)
            sent = time.perf_counter()

            def on_reply(message, error, sent=sent):
                with lock:
                    if message is not None:
                        latencies.append((time.perf_counter() - sent) * 1000.0)
                done.release()

            signed = Signed(stack.identity(v.vehicle_id), request_kind="request", reply_kind="decision")
            query_async(stack.session, stack.keys.arbiter_request(v.vehicle_id), req, Decision, 10.0, on_reply,
                        signed=signed)
        publish(stack.session, stack.keys.tick(), _tick(spec, run, k + 1, tuple(ids)), identity=conductor,
                kind="tick")
        if period_s is not None:
            time.sleep(max(0.0, period_s - (time.perf_counter() - step_start)))
    for _ in range(steps * n_vehicles):
        done.acquire(timeout=15.0)
    elapsed = time.perf_counter() - started
    publish(stack.session, stack.keys.tick(), _tick(spec, run, steps + 1).model_copy(update={"final": True}),
            identity=conductor, kind="tick")
    return latencies, elapsed


def _start_echo(stack: _Stack, key: str) -> None:
    """A bare echo queryable on `key` in another process, through the stack's router (stopped with the stack)."""
    from mindcavs_proto.bus import alive_instances

    env = dict(os.environ)
    echo = stack._spawn([sys.executable, "-m", "mindcavs.commands._zenoh_echo", stack.endpoint, key], env, "echo.log")
    deadline = time.monotonic() + 30.0
    while f"{key}/alive" not in alive_instances(stack.session, f"{key}/alive", timeout_s=0.5):
        if echo.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"echo queryable did not come up: {(stack.workdir / 'echo.log').read_text()[-2000:]}")
        time.sleep(0.1)


def _echo_floor(stack: _Stack, key: str, steps: int, period_s: float, *, decoded: bool = True) -> list[float]:
    """Round trips of the same request to the bare echo queryable on `key` (another process, the same router).

    `decoded`: what a round trip costs with no arbitration at all, sent and received the way `_drive` does
    (`query_async`, the reply decoded on a Zenoh thread of this process). Not `decoded`: Zenoh alone, a
    synchronous `get` of the request's bytes whose reply is taken as bytes (no pydantic on either side).
    """
    from mindcavs_proto import IntentRequest
    from mindcavs_proto.bus import query_async

    latencies: list[float] = []
    done = threading.Semaphore(0)
    for k in range(steps):
        step_start = time.perf_counter()
        req = _request("V0", 1, 20.0 + SPEED_MPS * k * 0.1, [], k, "bench-echo", f"V0:{k}")
        if decoded:
            sent = time.perf_counter()

            def on_reply(message, error, sent=sent):
                if message is not None:
                    latencies.append((time.perf_counter() - sent) * 1000.0)
                done.release()

            query_async(stack.session, key, req, IntentRequest, 10.0, on_reply)
            done.acquire(timeout=15.0)
        else:
            payload = req.model_dump_json().encode("utf-8")
            sent = time.perf_counter()
            replies = [r.ok.payload.to_bytes() for r in stack.session.get(key, payload=payload, timeout=10.0) if r.ok]
            if replies:
                latencies.append((time.perf_counter() - sent) * 1000.0)
        time.sleep(max(0.0, period_s - (time.perf_counter() - step_start)))
    return latencies


def bench_zenoh(
    seconds: float, throughput_batches: int, raw: dict[str, list[float]] | None = None, stage: Any = None
) -> dict[str, Any]:
    """Round trip at 1 and 50 vehicles (10 Hz), its transport floor, and back-to-back throughput, over a real router.

    `raw` receives every round-trip latency by part; `stage(name)` is called as each part starts.
    """
    out: dict[str, Any] = {"roundtrip": {}}
    raw = raw if raw is not None else {}
    stage = stage or (lambda name: None)
    with tempfile.TemporaryDirectory(prefix="bench-arbiter-") as tmp, _Stack(Path(tmp)) as stack:
        steps = max(5, int(round(seconds / 0.1)))
        stage("round trip: transport floor")
        echo_key = "bench/echo"
        _start_echo(stack, echo_key)
        for name, decoded in (("transport_floor", True), ("transport_floor_raw", False)):
            _echo_floor(stack, echo_key, 10, 0.1, decoded=decoded)  # warm-up
            floor = _echo_floor(stack, echo_key, steps, 0.1, decoded=decoded)
            raw[name] = floor
            out["roundtrip"][name] = {**_percentiles(floor), "samples": len(floor)}
        _drive(stack, 5, 10, 0.1, "warmup")
        for n in ROUNDTRIP_VEHICLES:
            stage(f"round trip: {n} vehicle(s) at 10 Hz")
            latencies, _ = _drive(stack, n, steps, 0.1, f"rt{n}")
            raw[f"vehicles_{n}"] = latencies
            out["roundtrip"][f"vehicles_{n}"] = {**_percentiles(latencies), "samples": len(latencies)}
        stage(THROUGHPUT_STAGE)
        n_tp = THROUGHPUT_VEHICLES
        latencies, elapsed = _drive(stack, n_tp, throughput_batches, None, "throughput")
        out["throughput_decisions_per_s"] = round(len(latencies) / elapsed, 1)
        out["throughput_detail"] = {
            "vehicles": n_tp,
            "batches": throughput_batches,
            "decisions": len(latencies),
            "seconds": round(elapsed, 3),
        }
    # A round trip whose vehicles offer more requests per second than the arbiter decides is saturated: its
    # queue grows for as long as the run lasts, so its latencies say how long the run was, not how fast it is.
    for n in ROUNDTRIP_VEHICLES:
        entry = out["roundtrip"][f"vehicles_{n}"]
        entry["offered_per_s"] = n * 10.0
        entry["saturated"] = n * 10.0 > out["throughput_decisions_per_s"]
    return out


def bench_signing(samples: int) -> dict[str, Any]:
    """What signing an audit record alone costs the arbiter, and cloud-audit's check of a record.

    In process, on sealed records: `sign` is the envelope and its bytes around the stored form (what
    `AuditShipper.commit` adds per record signed alone: a yielder's record, or one spooled after a restart; a
    decision's own record shares the reply's signature, `bus.sign_decision`); `verify_each` a full Verifier
    check of one record, and `verify_batched` cloud-audit's check per record when a write batch of linked
    records is authenticated by the last one's signature (domain.trust).
    """
    from cloud_audit.domain.trust import Offered, authenticate
    from cloud_audit.samples import sample_records, sample_trust
    from cloud_audit.store import canonical_json
    from mindcavs_proto import signed_record_bytes
    from mindcavs_proto.security import record_digest

    trust = sample_trust("mec-bench")
    records = sample_records("bench-sign", samples, mec_id="mec-bench")
    bodies = [canonical_json(r).encode("utf-8") for r in records]
    sign_ms: list[float] = []
    envelopes = []
    for record, body in zip(records, bodies, strict=True):
        t0 = time.perf_counter()
        envelope = trust.mec.sign("audit-record", record_digest(record.hash))
        signed_record_bytes(envelope, body)
        sign_ms.append((time.perf_counter() - t0) * 1e3)
        envelopes.append(envelope)
    verifier = trust.verifier()
    verify_ms: list[float] = []
    for record, envelope in zip(records, envelopes, strict=True):
        t0 = time.perf_counter()
        ok = verifier.verify("audit-record", record_digest(record.hash), envelope, record.mec_id)
        verify_ms.append((time.perf_counter() - t0) * 1e3)
        assert ok
    offered = [Offered(r, b.decode("utf-8"), e) for r, b, e in zip(records, bodies, envelopes, strict=True)]
    t0 = time.perf_counter()
    for i in range(0, len(offered), 100):  # the writer's default batch
        accepted, _ = authenticate(offered[i : i + 100], verifier)
        assert len(accepted) == len(offered[i : i + 100])
    batched_ms = (time.perf_counter() - t0) * 1e3 / len(offered)
    return {
        "records": samples,
        "algorithm": "ECDSA P-256 (new key sets)",
        "sign": {**_percentiles(sign_ms), "mean_ms": round(sum(sign_ms) / len(sign_ms), 4)},
        "verify_each": {**_percentiles(verify_ms), "mean_ms": round(sum(verify_ms) / len(verify_ms), 4)},
        "verify_batched_mean_ms": round(batched_ms, 4),
    }


def _drive_prepared(stack: _Stack, n_vehicles: int, steps: int, run_suffix: str) -> dict[str, Any]:
    """`_drive`'s back-to-back batches with the load generator's own work kept out of the timed window.

    Every request is encoded and signed, and every tick encoded and signed, before the clock starts; replies
    are kept as bytes with their arrival time and checked after it stops (decoded, and with security on their
    envelope verified in full, freshness judged at arrival). On a road each vehicle signs and checks on its own
    computer; here, sharing the arbiter's two cores, that work would be counted against the arbiter.
    Also returns the arbiter's and the router's CPU time per decision (/proc) over the window.
    """
    import zenoh
    from mindcavs_proto import Decision, RunInfo, decode, encode
    from mindcavs_proto.bus import ENCODING, publish
    from mindcavs_proto.security import Verifier, load_bundle, verify_attached

    from .bench_scale import proc_cpu_s

    spec = _scenario(n_vehicles, spacing_m=60.0)
    run = RunInfo(run_id=f"bench-{run_suffix}", scenario=spec, mode="mind", seed=0)
    conductor = stack.identity("sim-conductor")
    publish(stack.session, stack.keys.tick(), _tick(spec, run, 0), identity=conductor, kind="tick")
    time.sleep(0.3)  # let the arbiter take the run
    batches = []
    for k in range(steps):
        step_requests = _keep_lane_requests(spec, run, k)
        requests = []
        for v, req in zip(spec.vehicles, step_requests, strict=True):
            payload = encode(req)
            requests.append((stack.keys.arbiter_request(v.vehicle_id), payload,
                             stack.identity(v.vehicle_id).seal("request", payload)))
        tick = encode(_tick(spec, run, k + 1, tuple(r.request_id for r in step_requests)))
        batches.append((requests, tick, conductor.seal("tick", tick)))
    replies: list[tuple[bytes, bytes | None, float]] = []
    lock = threading.Lock()
    done = threading.Semaphore(0)

    def on_reply(reply: Any) -> None:
        if reply.ok is not None:
            attachment = reply.ok.attachment
            with lock:
                replies.append((reply.ok.payload.to_bytes(), attachment.to_bytes() if attachment else None,
                                time.time()))

    # as a vehicle that checks replies asks (bus._get): every queryable, every reply
    get_options = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
    pids = {"arbiter": stack.procs[1].pid, "router": stack.procs[0].pid}
    cpu_before = {name: proc_cpu_s(pid) or 0.0 for name, pid in pids.items()}
    started = time.perf_counter()
    for requests, tick, tick_attachment in batches:
        for key, payload, attachment in requests:
            stack.session.get(key, zenoh.handlers.Callback(on_reply, done.release), payload=payload,
                              encoding=ENCODING, timeout=10.0, attachment=attachment, **get_options)
        stack.session.put(stack.keys.tick(), tick, encoding=ENCODING, attachment=tick_attachment)
    for _ in range(steps * n_vehicles):
        done.acquire(timeout=15.0)
    elapsed = time.perf_counter() - started
    cpu_after = {name: proc_cpu_s(pid) or 0.0 for name, pid in pids.items()}
    publish(stack.session, stack.keys.tick(), _tick(spec, run, steps + 1).model_copy(update={"final": True}),
            identity=conductor, kind="tick")
    arrival = [0.0]
    verifier = (Verifier.from_bundle(load_bundle(stack.trust_bundle), clock=lambda: arrival[0])
                if stack.trust_bundle is not None else None)
    decisions = refused = 0
    for payload, attachment, arrived in replies:
        arrival[0] = arrived
        if verifier is not None and not verify_attached(verifier, "decision", payload, attachment):
            refused += 1
            continue
        decode(Decision, payload)
        decisions += 1
    n = max(decisions, 1)
    return {
        "decisions": decisions,
        "refused_replies": refused,
        "decisions_per_s": round(decisions / elapsed, 1),
        **{f"{name}_cpu_ms_per_decision": round((cpu_after[name] - cpu_before[name]) * 1000.0 / n, 4)
           for name in pids},
    }


def bench_security_throughput(batches: int, rounds: int = 2) -> dict[str, Any]:
    """Back-to-back throughput over Zenoh with security off, then on (signed ticks, requests and decisions).

    With security on, the arbiter verifies each request's envelope and signs each decision, error and audit
    record. The client's own signing and checking is done outside the timed window (`_drive_prepared`). The
    pair is run `rounds` times, alternating, and the best of each is kept (this machine's speed drifts by
    ±20 % within minutes); `arbiter_cpu_cost_pct` is the extra arbiter CPU per decision, what security costs
    an arbiter that has its cores to itself.
    """
    out: dict[str, Any] = {}
    best: dict[str, dict[str, Any]] = {}
    for _ in range(rounds):
        for name, secure in (("off", False), ("on", True)):
            with (tempfile.TemporaryDirectory(prefix="bench-arbiter-") as tmp,
                  _Stack(Path(tmp), secure=secure) as stack):
                _drive(stack, 5, 10, 0.1, "warmup")
                got = _drive_prepared(stack, THROUGHPUT_VEHICLES, batches, f"security-{name}")
            if name not in best or got["decisions_per_s"] > best[name]["decisions_per_s"]:
                best[name] = got
    for name, got in best.items():
        out[f"security_{name}_decisions_per_s"] = got["decisions_per_s"]
        out[f"security_{name}_decisions"] = got["decisions"]
        out[f"security_{name}_arbiter_cpu_ms_per_decision"] = got["arbiter_cpu_ms_per_decision"]
        out[f"security_{name}_router_cpu_ms_per_decision"] = got["router_cpu_ms_per_decision"]
    out["security_on_refused_replies"] = best["on"]["refused_replies"]
    off, on = out["security_off_decisions_per_s"], out["security_on_decisions_per_s"]
    out["throughput_cost_pct"] = round(100.0 * (off - on) / off, 1) if off else None
    cpu_off, cpu_on = (out[f"security_{n}_arbiter_cpu_ms_per_decision"] for n in ("off", "on"))
    out["arbiter_cpu_cost_pct"] = round(100.0 * (1.0 - cpu_off / cpu_on), 1) if cpu_on else None
    return out


def bench_bus_signing(samples: int) -> dict[str, Any]:
    """What the signed bus costs the arbiter per decision, in process: verify the request, sign the decision.

    The decision and its audit record are signed at once (`Identity.seal_with_record`): `sign_decision` is that
    envelope, its bytes as the reply's attachment and the record's signed stored form, i.e. the arbiter's
    whole signature work for one decided request besides checking the request. `per_decision_ms` adds the two.
    """
    from cloud_audit.samples import sample_records
    from cloud_audit.store import canonical_json
    from mindcavs_proto import encode, make_decision, signed_record_bytes
    from mindcavs_proto.intent import ValidatorVerdict

    with tempfile.TemporaryDirectory(prefix="bench-bus-") as tmp:
        _, identities = _bench_key_set(Path(tmp), ["V0"])
    mec, vehicle = identities["bench"], identities["V0"]
    requests = [encode(_request("V0", 1, 20.0 + i, [2], i, "bench-bus", f"V0:{i}")) for i in range(samples)]
    sealed = [(payload, vehicle.seal("request", payload)) for payload in requests]
    records = sample_records("bench-bus", samples, mec_id="bench")
    verify_ms, sign_ms = [], []
    for i, ((payload, attachment), record) in enumerate(zip(sealed, records, strict=True)):
        t0 = time.perf_counter()
        ok = mec.admit("request", payload, attachment, "V0")
        verify_ms.append((time.perf_counter() - t0) * 1e3)
        assert ok, ok
        decision = encode(make_decision(
            kind="NACK", request_id=f"V0:{i}", run_id="bench-bus", vehicle_id="V0", mec_id="bench", decided_step=i,
            effective_step=i + 2, modelled_latency_s=0.2, rationale="bench", reasoner="rules",
            verdict=ValidatorVerdict(ok=False, reasons=("bench",)),
        ))
        body = canonical_json(record).encode("utf-8")
        t0 = time.perf_counter()
        envelope = mec.seal_with_record(decision, record.hash)
        envelope.model_dump_json().encode("utf-8")
        signed_record_bytes(envelope, body)
        sign_ms.append((time.perf_counter() - t0) * 1e3)
    verify_mean, sign_mean = sum(verify_ms) / len(verify_ms), sum(sign_ms) / len(sign_ms)
    return {
        "requests": samples,
        "verify_request": {**_percentiles(verify_ms), "mean_ms": round(verify_mean, 4)},
        "sign_decision": {**_percentiles(sign_ms), "mean_ms": round(sign_mean, 4)},
        "per_decision_ms": round(verify_mean + sign_mean, 4),
    }


def arbiter(
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    signing_only: Annotated[bool, typer.Option(help="measure only the signing cost per decision (in process)")] = False,
    samples: Annotated[int, typer.Option(min=10, help="arbitrations timed per D size")] = 400,
    seconds: Annotated[float, typer.Option(min=0.5, help="duration of each 10 Hz round-trip run")] = 5.0,
    batches: Annotated[int, typer.Option(min=1, help="back-to-back batches of 200 for the throughput")] = 10,
    plot: Annotated[
        Path | None, typer.Option(help="also write the latency distributions as a PNG to this file", dir_okay=False)
    ] = None,
) -> None:
    """Arbitration compute p50/p99 at 10/50/200 active plans, Zenoh round trip at 1/50 vehicles, throughput.

    `roundtrip.transport_floor` is the same request answered by a bare echo queryable (no arbiter), and
    `transport_floor_raw` the same as bytes with a synchronous `get` (Zenoh alone, no decoding);
    `machine.python_reference_ms` is a fixed pure-Python loop, for comparing runs made at different times.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    result: dict[str, Any] = {"signing": bench_signing(min(samples * 5, 2000))}
    result["signing"]["bus"] = bench_bus_signing(min(samples * 5, 2000))
    if signing_only:
        result["machine"] = machine()
        typer.echo(json.dumps(result) if json_out else json.dumps(result, indent=2))
        return
    result["compute"] = {}
    compute_raw: dict[str, list[float]] = {}
    roundtrip_raw: dict[str, list[float]] = {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    # progress on stderr: stdout carries only the result
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        for n in COMPUTE_PLANS:
            task = bar.add_task(f"compute: {n} active plans", total=samples)
            result["compute"][f"plans_{n}"] = bench_compute(
                n, samples, raw=compute_raw, tick=lambda task=task: bar.advance(task)
            )
        stages = ["round trip: transport floor", *(f"round trip: {n} vehicle(s) at 10 Hz" for n in ROUNDTRIP_VEHICLES)]
        stages.append(THROUGHPUT_STAGE)
        task = bar.add_task("zenoh: starting router and arbiter", total=len(stages))

        def stage(name: str) -> None:
            bar.update(task, description=name, completed=stages.index(name) if name in stages else 0)

        result.update(bench_zenoh(seconds, batches, roundtrip_raw, stage))
        bar.update(task, completed=len(stages))
        bar.add_task("throughput in-process: the same batches, no transport", total=None)
        result["throughput_detail"]["in_process"] = bench_worker(THROUGHPUT_VEHICLES, batches)
        bar.add_task("throughput with security off, then on", total=None)
        result["security"] = bench_security_throughput(batches)
    result["machine"] = machine()
    if plot is not None:
        _plot(plot, compute_raw, roundtrip_raw, result["machine"])
    if json_out:
        typer.echo(json.dumps(result))
        return
    typer.echo(json.dumps(result, indent=2))


_FLOOR_LABELS = {
    "transport_floor": "bare echo (transport floor)",
    "transport_floor_raw": "bare echo, bytes only (Zenoh alone)",
}


def _plot(
    path: Path, compute_ms: dict[str, list[float]], roundtrip_ms: dict[str, list[float]], machine_info: dict
) -> None:
    """Two CDFs: arbitration compute per D size, and round trip (with its transport floor), with the targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, values in compute_ms.items():
        xs = np.sort(values)
        left.step(xs, np.arange(1, len(xs) + 1) / len(xs), where="post", label=name.replace("_", " ") + " in D")
    left.axvline(1.0, color="grey", ls="--", lw=0.8, label="target p99 @ 50 plans (1 ms)")
    left.axvline(5.0, color="grey", ls=":", lw=0.8, label="target p99 @ 200 plans (5 ms)")
    left.set(xscale="log", xlabel="one arbitration, CPU time [ms]", ylabel="fraction of requests", title="compute")
    for name, values in roundtrip_ms.items():
        if not values:
            continue
        xs = np.sort(values)
        label = _FLOOR_LABELS.get(name, name.replace("_", " "))
        right.step(xs, np.arange(1, len(xs) + 1) / len(xs), where="post", label=label)
    right.axvline(1.0, color="grey", ls="--", lw=0.8, label="target p50 (1 ms)")
    right.axvline(10.0, color="grey", ls=":", lw=0.8, label="target p99 (10 ms)")
    right.set(xscale="log", xlabel="vehicle get to decision [ms]", title="round trip over Zenoh (10 Hz)")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(
        f"mindcavs bench arbiter — {machine_info['cpus']} CPUs, loadavg {machine_info['loadavg_1m']}, "
        f"Python reference {machine_info['python_reference_ms']} ms",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def register(app: typer.Typer) -> None:
    """Add `mindcavs bench arbiter`."""
    attach(app).command("arbiter")(arbiter)
