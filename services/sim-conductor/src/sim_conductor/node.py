"""Conductor node: drives the lockstep over Zenoh and turns runs into files (thin adapter over domain/)."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from mindcavs_proto import (
    BSM,
    ArbiterStatus,
    BatchDecided,
    Control,
    Directive,
    Keys,
    RunInfo,
    RunResult,
    ScenarioSpec,
    TelemetryFrame,
    Tick,
    bus,
    encode,
    last_chunk,
    run_id,
)
from mindcavs_proto.security import OPEN, Identity

from .backfill import WAIT_FOR_AUDIT_S, AuditBackfill
from .domain.faults import FaultPlan
from .domain.goals import all_goals_satisfied
from .domain.metrics import compute_metrics
from .domain.world import World, frame_from_bsms
from .runfiles import build_manifest, finished_run_ids, merge_results, write_json, write_telemetry

log = logging.getLogger("sim_conductor")

# The traffic metrics of a run (docs/metrics.md), in results.json after the paper's
TRAFFIC_FIELDS = (
    "goal_reach_rate", "mean_vehicle_completion_time_s", "mean_speed_mps", "background_mean_speed_mps",
    "mean_delay_s", "standstill_vehicle_s", "crashed_vehicles", "lane_conflict_frames",
)


def _directive_fields(control: Control | None) -> dict[str, object]:
    if control is None:
        return {}
    return {"directive_id": control.directive_id, "directive_complied": control.directive_complied}


NOTICE_STEPS_BEHIND = 3  # how late a batch notice may come and still be kept
MAX_OFFENDERS = 1024  # (reason, offender) pairs remembered for logging once


class ConductorError(RuntimeError):
    """The experiment cannot go on (peers missing, stopped); the message says which and why."""


@dataclass
class _StepControls:
    """Controls received for the step being waited on, guarded by a condition variable."""

    run_id: str = ""
    step: int = -1
    received: dict[str, Control] = field(default_factory=dict)
    # The collector sleeps until this many controls are in (it needs at least that many): waking it for every
    # one of a hundred controls cost more than the check it then makes.
    wake_at: int = 0


class Conductor:
    """Runs experiments: one lockstep loop per run, files per run, results.json at the end of each run."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        *,
        control_timeout_s: float,
        start_timeout_s: float,
        status_timeout_s: float,
        stop: threading.Event | None = None,
        batch_notice_timeout_s: float = 5.0,
        hold_on_arbiter_loss: bool = True,
        arbiter_hold_timeout_s: float = 120.0,
        faults: FaultPlan | None = None,
        identity: Identity = OPEN,
    ) -> None:
        self._faults = faults or FaultPlan()
        # Signs ticks and what it sends the store; admits only controls signed by their vehicle and batch
        # notices signed by a MEC (security off: OPEN signs and checks nothing).
        self._identity = identity
        self._session = session
        self._hold_on_arbiter_loss = hold_on_arbiter_loss
        self._arbiter_hold_timeout_s = arbiter_hold_timeout_s
        self._arbiter_tokens: set[str] = set()  # mec-arbiter liveliness tokens present now
        self._batch_notice_timeout_s = batch_notice_timeout_s
        # by (run id, request step), then by MEC: every region's arbiter announces every batch
        self._notices: dict[tuple[str, int], dict[str, BatchDecided]] = {}
        self._region_names: tuple[str, ...] = ()  # the current run's MEC regions (none: the road's one arbiter)
        self._region_notice_subs: list[Any] = []
        # set when a notice did not come (the arbiter is down): no more waiting until a notice arrives again
        self._notices_lost = False
        self._keys = keys
        self._control_timeout_s = control_timeout_s
        self._start_timeout_s = start_timeout_s
        self._status_timeout_s = status_timeout_s
        self._stop = stop or threading.Event()
        self._cond = threading.Condition()
        self._controls = _StepControls()
        self._alive_agents: set[str] = set()
        self.refusals: dict[str, int] = {}  # inputs dropped, by reason (logged at each run's end)
        self._offenders: set[tuple[str, str]] = set()
        self._tick_pub = bus.declare_lockstep_publisher(session, keys.tick())
        # never put on: its matching status says whether anyone subscribes to some vehicle's BSM key (declared
        # now, so it is settled before the first run)
        self._bsm_watch = session.declare_publisher(keys.bsm_all())
        self._subscriber = bus.subscribe(session, keys.control_all(), Control, self._on_control, identity=identity,
                                         kind="control", subject_of_key=last_chunk)
        self._notice_sub = bus.subscribe(session, keys.arbiter_batch_decided(), BatchDecided, self._on_notice,
                                         identity=identity, kind="directive")
        self._liveliness_sub = session.liveliness().declare_subscriber(
            keys.alive_all("vehicle-agent"), self._on_agent_liveliness, history=True
        )
        self._arbiter_sub = session.liveliness().declare_subscriber(
            keys.alive_all("mec-arbiter"), self._on_arbiter_liveliness, history=True
        )
        self._backfill = AuditBackfill(session, keys)

    def signature_refusals(self) -> dict[str, int]:
        """Inputs whose envelope failed verification since start, by reason (empty with security off)."""
        verifier = self._identity.verifier
        return {k: v for k, v in verifier.snapshot().items() if k != "accepted"} if verifier is not None else {}

    def _store_bound(self, run_id: str, key: str, kind: str, payload: bytes) -> None:
        """Publish (and keep for resending) one message for the store, with its envelope."""
        self._backfill.put(run_id, key, payload, bus.ENCODING, attachment=self._identity.seal(kind, payload))

    # --- Zenoh callbacks (zenoh threads): only record and notify -------------------------------

    def _refuse(self, reason: str, offender: str, message: str) -> None:
        """Count a dropped input (under the condition's lock); log it once per reason and offender."""
        self.refusals[reason] = self.refusals.get(reason, 0) + 1
        if (reason, offender) in self._offenders or len(self._offenders) >= MAX_OFFENDERS:
            return
        self._offenders.add((reason, offender))
        log.warning("dropped %s from %s: %s (further ones are only counted)", reason, offender, message)

    def _on_control(self, control: Control, key: str) -> None:
        if last_chunk(key) != control.vehicle_id:
            with self._cond:
                self._refuse("control_vehicle_mismatch", key, f"control for {control.vehicle_id} arrived on {key}")
            return
        with self._cond:
            c = self._controls
            if control.run_id == c.run_id and control.step == c.step:
                c.received[control.vehicle_id] = control
                if len(c.received) >= c.wake_at:
                    self._cond.notify_all()

    def _on_notice(self, notice: BatchDecided, _key: str) -> None:
        with self._cond:
            armed = self._controls
            # The notice of the batch of step k comes while step k + 1 is armed (k + 2.. if it is late); any other
            # is no notice this run will use, and keeping it would let a flood of them grow `_notices`.
            if notice.run_id != armed.run_id or not armed.step - NOTICE_STEPS_BEHIND <= notice.step <= armed.step:
                self._refuse(
                    "notice_outside_window", notice.mec_id,
                    f"batch notice of {notice.run_id} step {notice.step} while step {armed.step} of {armed.run_id} "
                    "is armed",
                )
                return
            self._notices.setdefault((notice.run_id, notice.step), {})[notice.mec_id] = notice
            self._notices_lost = False
            self._cond.notify_all()

    def _await_notice(self, run_id: str, request_step: int, *, hold: bool = False) -> tuple[Directive, ...]:
        """The directives of the batch of `request_step`, once the arbiter says it is decided (bounded wait).

        Listing them in the tick two steps after the requests makes the step at which a yielder learns of a
        directive depend only on the run, never on when the notice arrived. After a notice that never came (the
        arbiter is down) the conductor does not wait again until some notice arrives: a run without its arbiter
        is not deterministic anyway, and it must not crawl at one timeout per step.

        With `hold`, an arbiter that dies during the wait is waited for as `_hold_for_arbiter` does (the clock
        stands still however long its restart takes), and the notice then gets a fresh wait.
        """
        deadline = time.monotonic() + self._batch_notice_timeout_s
        with self._cond:
            while len(self._notices.get((run_id, request_step), ())) < self._expected_arbiters:
                if self._notices_lost:
                    return ()
                if hold and len(self._arbiter_tokens) < self._expected_arbiters:
                    if not self._hold_during_notice_wait(request_step):
                        self._notices_lost = True
                        return ()
                    deadline = time.monotonic() + self._batch_notice_timeout_s
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    self._notices_lost = True
                    log.error("no batch notice for step %d of %s within %.1f s: no directives listed",
                              request_step, run_id, self._batch_notice_timeout_s)
                    return ()
                self._cond.wait(remaining)
            notices = self._notices.pop((run_id, request_step))
            for key in [k for k in self._notices if k[0] != run_id or k[1] < request_step]:
                del self._notices[key]
        return tuple(d for mec_id in sorted(notices) for d in notices[mec_id].directives if d.run_id == run_id)

    @property
    def _expected_arbiters(self) -> int:
        """How many arbiters the current run has: one per MEC region."""
        return max(1, len(self._region_names))

    def _watch_regions(self, scenario: ScenarioSpec) -> None:
        """Listen to the batch notices of each of the run's MEC regions (the road's own key covers one region)."""
        for subscriber in self._region_notice_subs:
            subscriber.undeclare()
        self._region_notice_subs = []
        names = scenario.regions.names if scenario.regions is not None else ()
        with self._cond:
            self._region_names = names
        for name in names:
            if name != self._keys.region:
                self._region_notice_subs.append(bus.subscribe(
                    self._session, Keys(name).arbiter_batch_decided(), BatchDecided, self._on_notice,
                    identity=self._identity, kind="directive"))

    def _hold_during_notice_wait(self, request_step: int) -> bool:
        """Under `_cond`: wait (bounded by the hold timeout) for every region's arbiter to be alive again; False if
        they did not all come."""
        log.warning("mec-arbiter liveliness lost while waiting for the batch notice of step %d: holding the clock "
                    "until it is back", request_step)
        held_s = self._wait_for_arbiter()
        if held_s is None:
            log.error("mec-arbiter not back within %.0f s: no directives listed for the batch of step %d",
                      self._arbiter_hold_timeout_s, request_step)
            return False
        log.warning("mec-arbiter is back after %.1f s (wall): the wait for the notice of step %d resumes", held_s,
                    request_step)
        return True

    def _wait_for_arbiter(self) -> float | None:
        """Under `_cond`: until every region's arbiter is alive (one without regions), bounded by the hold timeout;
        the wall seconds it took, or None."""
        held_from = time.monotonic()
        deadline = held_from + self._arbiter_hold_timeout_s
        while len(self._arbiter_tokens) < self._expected_arbiters:
            remaining = deadline - time.monotonic()
            if self._stop.is_set():
                raise ConductorError("stopped by signal")
            if remaining <= 0:
                return None
            self._cond.wait(min(remaining, 0.5))
        return time.monotonic() - held_from

    def _on_agent_liveliness(self, sample: zenoh.Sample) -> None:
        vehicle_id = last_chunk(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive_agents.add(vehicle_id)
            else:
                self._alive_agents.discard(vehicle_id)
                log.error("vehicle-agent %s is gone", vehicle_id)
            self._cond.notify_all()

    def _on_arbiter_liveliness(self, sample: zenoh.Sample) -> None:
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._arbiter_tokens.add(str(sample.key_expr))
            else:
                self._arbiter_tokens.discard(str(sample.key_expr))
            self._cond.notify_all()

    def _hold_for_arbiter(self, step: int) -> bool:
        """Publish no tick while no arbiter is alive (a restart): sim time stands still, so the run cannot depend
        on how long the restart takes. Bounded by the hold timeout; False if the run must go on without it."""
        with self._cond:
            if len(self._arbiter_tokens) >= self._expected_arbiters:
                return True
            log.warning("mec-arbiter liveliness lost before step %d: holding the clock until it is back", step)
            held_s = self._wait_for_arbiter()
        if held_s is None:
            log.error("mec-arbiter not back within %.0f s: step %d and the rest of the run go on without it",
                      self._arbiter_hold_timeout_s, step)
            return False
        log.warning("mec-arbiter is back after %.1f s (wall): step %d resumes", held_s, step)
        return True

    # --- experiment -------------------------------------------------------------------------

    def wait_for_peers(self, scenario: ScenarioSpec, mode: str) -> None:
        """Block until every connected vehicle's agent (and the arbiter in mind mode) is alive."""
        wanted = set(scenario.connected_vehicle_ids)
        deadline = time.monotonic() + self._start_timeout_s
        with self._cond:
            while not wanted <= self._alive_agents:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    missing = ", ".join(sorted(wanted - self._alive_agents))
                    raise ConductorError(f"vehicle agents not alive after {self._start_timeout_s:.0f} s: {missing}")
                self._cond.wait(min(remaining, 0.2))
        if mode in ("mind", "fcfs"):
            wanted_arbiters = max(1, len(scenario.regions.names) if scenario.regions is not None else 0)
            while len(bus.alive_instances(self._session, self._keys.alive_all("mec-arbiter"),
                                          timeout_s=0.5)) < wanted_arbiters:
                if time.monotonic() > deadline or self._stop.is_set():
                    raise ConductorError(f"mode {mode!r} needs {wanted_arbiters} mec-arbiter(s) (one per region), "
                                         "which are not all alive")
                time.sleep(0.1)

    def run_experiment(
        self, scenario: ScenarioSpec, mode: str, seed: int, runs: int, out_dir: Path, *, resume: bool = False
    ) -> dict[str, Any]:
        """Run `runs` runs with seeds seed..seed+runs-1; write run folders and results.json; return results.

        With `resume`, runs already recorded in results.json whose telemetry file exists are kept.
        """
        out_dir.mkdir(parents=True, exist_ok=True)
        done = finished_run_ids(out_dir) if resume else set()
        todo = [seed + i for i in range(runs) if run_id(scenario.name, mode, seed + i) not in done]
        if len(todo) < runs:
            log.info("resume: %d of %d runs already in %s", runs - len(todo), runs, out_dir)
        if todo:
            self.wait_for_peers(scenario, mode)
        results: dict[str, Any] = {}
        for index, run_seed in enumerate(todo):
            entry = self.run_once(scenario, mode, run_seed, out_dir)
            results = merge_results(out_dir / "results.json", [entry])
            log.info(
                "run %d/%d %s: completed=%s time=%.1f s gaps=%d brakes=%d/%d decisions=%s",
                index + 1, len(todo), entry["run_id"], entry["completed"], entry["completion_time_s"],
                entry["gap_violations"], entry["unnecessary_braking"], entry["unnecessary_braking_windowed"],
                entry["decisions"],
            )
        return results

    def run_once(self, scenario: ScenarioSpec, mode: str, seed: int, out_dir: Path) -> dict[str, Any]:
        """One lockstep run; returns its results.json entry."""
        manifest = build_manifest(scenario, mode, seed, self._faults.text)
        run_id = manifest.run_id
        run_dir = out_dir / run_id
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "manifest.json", manifest.model_dump(mode="json"))
        self._store_bound(run_id, self._keys.manifest(run_id), "manifest", encode(manifest))

        world = World(scenario, seed=seed)
        # Everyone sees the scenario as realised for this seed (jitter applied), as the world was built from it
        info = RunInfo(run_id=run_id, scenario=world.scenario, mode=mode, seed=seed)  # type: ignore[arg-type]
        connected = set(world.scenario.connected_vehicle_ids)
        self._watch_regions(world.scenario)
        frames: list[TelemetryFrame] = []
        failed: set[str] = set()
        requests_closed: tuple[str, ...] = ()
        requests_closed_regions: tuple[str, ...] = ()
        notice_for: int | None = None  # the request step whose batch notice the next tick waits for
        statuses: dict[str, str] = {}  # each vehicle's latest control status, written into its frames
        telemetry_key = self._keys.telemetry(run_id)
        max_steps = int(round(scenario.timeout_s / scenario.dt_s))
        wall_start = time.perf_counter()
        hold = self._hold_on_arbiter_loss and mode in ("mind", "fcfs")
        while True:
            if self._stop.is_set():
                raise ConductorError("stopped by signal")
            step, sim_time_s = world.step, world.sim_time_s
            if hold:
                hold = self._hold_for_arbiter(step)
            bsms = world.bsms()
            frame = frame_from_bsms(step, sim_time_s, bsms)  # the same BSMs: they are made once a step
            final = (scenario.stop_at_goals and all_goals_satisfied(scenario, frame)) or step >= max_steps
            directives: tuple[Directive, ...] = ()
            if notice_for is not None:
                directives = self._await_notice(run_id, notice_for, hold=hold)
                notice_for = None
            # a declared outage: the arbiter drops the batch this tick closes, so it announces none
            unreachable = mode in ("mind", "fcfs") and self._faults.arbiter_down(step, scenario.dt_s)
            if mode == "mind" and requests_closed and not unreachable:
                notice_for = step - 1
            with self._cond:  # arm the control collector before the tick can be answered
                self._controls = _StepControls(run_id=run_id, step=step)
            tick = Tick(
                run_id=run_id, step=step, sim_time_s=sim_time_s, bsms=bsms, requests_closed=requests_closed,
                requests_closed_regions=requests_closed_regions, run=info if step == 0 else None, final=final,
                directives=directives,
                arbiter_unreachable=unreachable,
            )
            self._publish_bsms(bsms)
            bus.put_signed(self._tick_pub, tick, identity=self._identity, kind="tick")
            if final:
                self._record_frame(frames, frame, statuses, telemetry_key)
                break
            # Agents set up their policy on step 0 (a MARL agent imports torch then): wait longer for it.
            timeout_s = self._start_timeout_s if step == 0 else self._control_timeout_s
            controls = self._collect_controls(scenario, failed, timeout_s)
            statuses.update({vid: c.status for vid, c in controls.items() if vid in connected})
            yielding = {vid: c for vid, c in controls.items() if vid in connected and c.directive_id is not None}
            self._record_frame(frames, frame, statuses, telemetry_key, yielding)
            requests = []
            request_regions = []
            for vehicle_id, control in sorted(controls.items()):
                if vehicle_id not in connected:
                    continue  # background traffic drives itself; a stray agent of that id is not listened to
                world.apply_control(vehicle_id, control.target_lane, control.target_speed_mps, control.turn_signal,
                                    control.lateral_offset_m)
                if control.request_id:
                    requests.append(control.request_id)
                    request_regions.append(control.request_region or "")
            requests_closed = tuple(requests)
            # with several regions each arbiter decides the requests sent to it (a request naming no region
            # is listed under none, so no arbiter waits for it)
            requests_closed_regions = tuple(request_regions) if self._region_names else ()
            world.advance()
        wall_s = time.perf_counter() - wall_start

        write_telemetry(run_dir / "telemetry.jsonl", frames)
        metrics = compute_metrics(world.scenario, frames)
        decisions = self._decision_counts(run_id) if mode in ("mind", "fcfs") else {"ACK": 0, "PLAN": 0, "NACK": 0}
        entry = {
            "run_id": run_id,
            "scenario": scenario.name,
            "mode": mode,
            "seed": seed,
            **{k: metrics.as_dict()[k] for k in (
                "completed", "completion_time_s", "gap_violations", "unnecessary_braking",
                "unnecessary_braking_windowed",
            )},
            "min_pair_distance_m": metrics.as_dict().get("min_pair_distance_m"),
            **{k: metrics.as_dict()[k] for k in TRAFFIC_FIELDS},
            "decisions": decisions,
            "failed_agents": sorted(failed),
            "steps": len(frames),
            "wall_time_s": round(wall_s, 3),
            "dir": str(run_dir),
        }
        write_json(run_dir / "metrics.json", entry)
        if self.refusals:
            log.warning("inputs dropped so far, by reason: %s", self.refusals)
        refused = self.signature_refusals()
        if refused:
            log.warning("inputs refused by their signature so far, by reason: %s", refused)
        result = RunResult.model_validate({k: v for k, v in entry.items() if k in RunResult.model_fields})
        self._store_bound(run_id, self._keys.run_result(run_id), "run-result", encode(result))
        return entry

    def _publish_bsms(self, bsms: tuple[BSM, ...]) -> None:
        """Each vehicle's BSM on its own key, for outside observers (agents read the tick): encoded only while
        someone subscribes to it."""
        if not self._bsm_watch.matching_status.matching:
            return
        for bsm in bsms:
            bus.publish(self._session, self._keys.bsm(bsm.vehicle_id), bsm)

    def _record_frame(
        self,
        frames: list[TelemetryFrame],
        frame: TelemetryFrame,
        statuses: dict[str, str],
        key: str,
        yielding: dict[str, Control] | None = None,
    ) -> None:
        """Stamp each vehicle's status (and any directive it executes) into the step's frame, keep and publish it."""
        if statuses:
            yielding = yielding or {}
            frame = frame.model_copy(update={"vehicles": tuple(
                v.model_copy(
                    update={"status": statuses.get(v.vehicle_id), **_directive_fields(yielding.get(v.vehicle_id))}
                )
                for v in frame.vehicles
            )})
        frames.append(frame)
        self._store_bound(last_chunk(key), key, "telemetry", frame.model_dump_json(exclude_none=True).encode())

    def _collect_controls(self, scenario: ScenarioSpec, failed: set[str], timeout_s: float) -> dict[str, Control]:
        """Wait for the control of every live, non-failed vehicle for the armed step."""
        deadline = time.monotonic() + timeout_s
        connected = set(scenario.connected_vehicle_ids)
        with self._cond:
            while True:
                received = self._controls.received.keys()
                expected = (connected - failed) & (self._alive_agents | received)
                if expected <= received:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    late = expected - received
                    for vehicle_id in sorted(late):
                        log.error("vehicle-agent %s sent no control for step %d: marked failed for this run",
                                  vehicle_id, self._controls.step)
                    failed |= late
                    break
                self._controls.wake_at = len(expected)  # received ⊇ expected needs at least this many
                self._cond.wait(remaining)
            for vehicle_id in scenario.connected_vehicle_ids:
                if vehicle_id not in self._alive_agents and vehicle_id not in failed:
                    log.error("vehicle-agent %s is not alive: marked failed for this run", vehicle_id)
                    failed.add(vehicle_id)
            return dict(self._controls.received)

    def _decision_counts(self, run_id: str) -> dict[str, int]:
        """Ask each region's arbiter how many ACK / PLAN / NACK it gave in this run, summed (an arbiter that does
        not answer counts zeros)."""
        total = {"ACK": 0, "PLAN": 0, "NACK": 0}
        for keys in [Keys(name) for name in self._region_names] or [self._keys]:
            try:
                status = bus.query(
                    self._session, f"{keys.arbiter_status()}?run_id={run_id}", None, ArbiterStatus,
                    timeout_s=self._status_timeout_s, signed=bus.Signed(self._identity, reply_kind="status"),
                )
            except bus.QueryError as exc:
                log.error("arbiter status query on %s failed: %s", keys.prefix, exc)
                status = None
            if status is None:
                log.error("the arbiter of %s did not answer the status query for %s; its decisions recorded as 0",
                          keys.prefix, run_id)
                continue
            for kind in total:
                total[kind] += int(status.decisions.get(kind, 0))
        return total

    def close(self) -> None:
        # Stopped by a signal: no waiting for a cloud-audit that is down (the launcher is tearing down).
        self._backfill.close(wait_for_audit_s=0.0 if self._stop.is_set() else WAIT_FOR_AUDIT_S)
        self._subscriber.undeclare()
        self._notice_sub.undeclare()
        for subscriber in self._region_notice_subs:
            subscriber.undeclare()
        self._liveliness_sub.undeclare()
        self._arbiter_sub.undeclare()
        self._tick_pub.undeclare()
        self._bsm_watch.undeclare()
