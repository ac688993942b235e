"""Agent node: turns ticks into controls over Zenoh, and talks to the arbiter (thin adapter over domain/)."""

from __future__ import annotations

import importlib
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh
from mindcavs_proto import (
    BSM,
    Control,
    Decision,
    Goal,
    Keys,
    Observation,
    RunInfo,
    Tick,
    VehicleStatus,
    bus,
    parse_goal_phrase,
)
from mindcavs_proto.security import OPEN, Identity

from .domain.ia import IsolatedAutonomyPolicy
from .domain.lanes import turn_signal
from .domain.mind import MindAgent
from .domain.perception import observe, perceive, perception_rng, scene_grid
from .domain.safety_filter import FilterInfo, FilterParams, SafetyFilter

log = logging.getLogger("vehicle_agent")

ARBITRATED_MODES = ("mind", "fcfs")


@dataclass
class _RunStats:
    """What the node counts per run, logged when the run ends."""

    steps: int = 0
    filter_speed_reductions: int = 0
    filter_lane_holds: int = 0
    filter_solves: int = 0
    statuses: dict[str, int] = field(default_factory=dict)


class AgentNode:
    """One vehicle: a worker thread handles ticks in order; Zenoh callbacks only enqueue or set flags.

    Ticks come in through `deliver` from the process's one tick subscription (host.AgentHost), so a process that
    drives many vehicles decodes and verifies each tick once, not once per vehicle.

    Per step: observation -> the run mode's policy (ia, mind, fcfs, marl) -> safety filter -> Control. In the
    arbitrated modes (mind, fcfs) the IntentRequest is sent before the Control that names it, and from step
    k + 2 on the worker waits (bounded) for the reply to a request of step k before computing the control
    (docs/protocol.md). A liveliness subscriber on the arbiter's tokens turns "arbiter gone" into a fallback.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        vehicle_id: str,
        *,
        goal_override: str | None,
        delta_max_s: float,
        reply_wait_wall_s: float,
        sensor_range_m: float,
        retry_backoff_s: float = 1.0,
        fcfs_retry_jitter_s: float = 1.0,
        preload_marl: bool = False,
        perception_noise_x_m: float = 0.0,
        perception_noise_speed_mps: float = 0.0,
        identity: Identity = OPEN,
        own_worker: bool = True,
    ) -> None:
        self._session = session
        # Signs this vehicle's controls and requests; admits only ticks signed by the conductor and replies
        # signed by a MEC (security off: OPEN signs and checks nothing).
        self._identity = identity
        self._keys = keys
        self.vehicle_id = vehicle_id
        self._goal_override: Goal | None = parse_goal_phrase(goal_override) if goal_override else None
        self._delta_max_s = delta_max_s
        self._reply_wait_wall_s = reply_wait_wall_s
        self._sensor_range_m = sensor_range_m
        self._noise_x_m = perception_noise_x_m
        self._noise_speed_mps = perception_noise_speed_mps
        self._perception_rng = perception_rng(0, vehicle_id)
        self._retry_backoff_s = retry_backoff_s
        self._fcfs_retry_jitter_s = fcfs_retry_jitter_s
        self._ticks: queue.Queue[Tick | None] = queue.Queue()
        self._replies: dict[str, tuple[Any, Exception | None]] = {}
        self._reply_cond = threading.Condition()
        # Arbiter liveliness, written by the Zenoh callback, read by the worker
        self._alive_lock = threading.Lock()
        self._arbiter_tokens: set[str] = set()
        self._arbiter_gone = False  # every token seen has disappeared (never True before one was seen)
        self._arbiter_losses = 0
        self._losses_seen = 0
        self._declared_down = False  # the last tick declared the arbiter unreachable (the conductor's fault plan)
        self._unsent: set[str] = set()  # requests made during a declared outage: never sent, never answered
        self._request_region: str | None = None  # the MEC region this step's request went to (several regions)
        self._run: RunInfo | None = None
        self._mind: MindAgent | None = None
        self._ia: IsolatedAutonomyPolicy | None = None
        self._marl: Any = None
        self._filter: SafetyFilter | None = None
        self._stats = _RunStats()
        self._run_open = False
        self._marl_module: Any = None
        self._marl_error: str | None = None
        self._marl_lock = threading.Lock()
        if preload_marl:
            threading.Thread(target=self._load_marl_module, name="marl-preload", daemon=True).start()
        self._control_pub = bus.declare_lockstep_publisher(session, keys.control(vehicle_id))
        # Without its own worker the node's steps are run by whoever calls `handle` (host.VehicleGroup).
        self._worker: threading.Thread | None = None
        if own_worker:
            self._worker = threading.Thread(target=self._work, name=f"agent-{vehicle_id}", daemon=True)
            self._worker.start()
        self._stopped = False
        self._alive_sub = session.liveliness().declare_subscriber(
            keys.alive_all("mec-arbiter"), self._on_arbiter_liveliness, history=True
        )

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session this vehicle speaks on (its own, when each hosted vehicle logs in as itself)."""
        return self._session

    @property
    def has_own_worker(self) -> bool:
        """Whether the node runs its steps on a thread of its own (else a host.VehicleGroup calls `handle`)."""
        return self._worker is not None

    def deliver(self, tick: Tick) -> None:
        """Queue a tick for the node's own worker (already decoded and verified by the process's one tick
        subscription, see host.py)."""
        if self._worker is None:
            raise RuntimeError(f"{self.vehicle_id} has no worker of its own: its group runs handle()")
        self._ticks.put(tick)

    def handle(self, tick: Tick, reply_deadline: float | None = None) -> None:
        """One step on the caller's thread. `reply_deadline` (time.monotonic()) bounds the wait for a due reply;
        None: `reply_wait_wall_s` from now. A failure is logged and stays this vehicle's."""
        try:
            self._handle_tick(tick, reply_deadline)
        except Exception:  # a bug in one step must not silence the vehicle for the rest of the run
            log.exception("%s: failed to handle tick %d", self.vehicle_id, tick.step)

    def finish(self) -> None:
        """The run's summary, once no more ticks will be handled (what the own worker does when it stops)."""
        self._end_run("agent stopped")

    def stop(self) -> None:
        """Ask the worker to finish after the ticks already queued; returns at once (close() waits)."""
        if not self._stopped:
            self._stopped = True
            self._alive_sub.undeclare()
            if self._worker is not None:
                self._ticks.put(None)

    def close(self) -> None:
        self.stop()
        if self._worker is not None:
            self._worker.join(timeout=5)
        self._control_pub.undeclare()

    # --- Zenoh callbacks -----------------------------------------------------------------------------------

    def _on_arbiter_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._arbiter_tokens.add(key)
                self._arbiter_gone = False
                log.info("%s: arbiter alive (%s)", self.vehicle_id, key)
            else:
                self._arbiter_tokens.discard(key)
                if not self._arbiter_tokens:
                    self._arbiter_gone = True
                    self._arbiter_losses += 1
                log.warning("%s: arbiter liveliness lost (%s)", self.vehicle_id, key)

    def _answers(self, decision: Decision, request_id: str) -> bool:
        """A genuine MEC decision replayed from another request is not this request's answer."""
        return decision.request_id == request_id and decision.vehicle_id == self.vehicle_id

    def _on_reply(self, request_id: str, decision: Any, error: Exception | None) -> None:
        with self._reply_cond:
            self._replies[request_id] = (decision, error)
            self._reply_cond.notify_all()

    # --- worker thread -------------------------------------------------------------------------------------

    def _work(self) -> None:
        while (tick := self._ticks.get()) is not None:
            self.handle(tick)
        self.finish()

    def _start_run(self, run: RunInfo) -> None:
        self._end_run("a new run started")
        self._run = run
        self._run_open = True
        self._stats = _RunStats()
        with self._reply_cond:
            self._replies.clear()
        self._declared_down = False
        self._unsent.clear()
        with self._alive_lock:
            self._losses_seen = self._arbiter_losses  # losses before this run are not this run's business
        scenario = run.scenario
        self._perception_rng = perception_rng(run.seed, self.vehicle_id)
        spec = scenario.vehicle(self.vehicle_id)
        goal = self._goal_override or spec.goal
        self._mind = None
        self._ia = None
        self._marl = None
        params = FilterParams(dt_s=scenario.dt_s, d_safe_m=scenario.d_safe_m)
        if self._filter is None or self._filter.params != params:
            self._filter = SafetyFilter(scenario.road, params)
        else:
            self._filter.reset(scenario.road)
        if run.mode == "ia":
            self._ia = IsolatedAutonomyPolicy(self.vehicle_id, goal, scenario.road)
        elif run.mode in ARBITRATED_MODES:
            self._mind = MindAgent(
                self.vehicle_id, goal, scenario.road, scenario.dt_s, delta_max_s=self._delta_max_s,
                retry_backoff_s=self._retry_backoff_s,
                retry_jitter_s=self._fcfs_retry_jitter_s if run.mode == "fcfs" else 0.0,
                # fcfs never revises: once NACKed, a vehicle proposes plans that open the gap locally
                open_gap_after_nack=run.mode == "fcfs",
                seek_gap_after_nack=run.mode == "mind",
                priority_class=spec.priority_class,
            )
            self._mind.reset(run.run_id, run.seed)
        elif run.mode == "marl":
            self._marl = self._make_marl_policy(goal)
        else:
            log.error("%s: mode %r is not built; keeping lane", self.vehicle_id, run.mode)
        log.info("%s: run %s (%s), goal %s", self.vehicle_id, run.run_id, run.mode, goal.model_dump())

    def _end_run(self, why: str) -> None:
        """Log the run's counters once (final tick, a new run, or shutdown)."""
        if not self._run_open or self._run is None:
            return
        self._run_open = False
        stats = self._stats
        parts = {
            "steps": stats.steps,
            "statuses": dict(sorted(stats.statuses.items())),
            "filter_speed_reductions": stats.filter_speed_reductions,
            "filter_lane_holds": stats.filter_lane_holds,
            "filter_solves": stats.filter_solves,
        }
        if self._mind is not None:
            parts.update(self._mind.counters.as_dict())
        if self._identity.verifier is not None:  # ticks and replies refused by their signature, by reason
            parts.update({f"refused_{k}": v for k, v in self._identity.verifier.snapshot().items() if k != "accepted"})
        log.info("%s: run %s ended (%s): %s", self.vehicle_id, self._run.run_id, why,
                 " ".join(f"{k}={v}" for k, v in parts.items()))

    def _handle_tick(self, tick: Tick, reply_deadline: float | None = None) -> None:
        if tick.run is not None:
            if not any(v.vehicle_id == self.vehicle_id for v in tick.run.scenario.vehicles):
                self._end_run("a run without this vehicle started")
                self._run = None
                return
            if not any(v.vehicle_id == self.vehicle_id and v.connected for v in tick.run.scenario.vehicles):
                # highway-env drives it as background traffic: no controls, no requests (nobody would read them)
                self._end_run("a run in which this vehicle is background traffic started")
                self._run = None
                log.info("%s is background traffic in %s: idle for that run", self.vehicle_id, tick.run_id)
                return
            self._start_run(tick.run)
        run = self._run
        if run is None or tick.run_id != run.run_id:
            return
        if tick.final:
            self._end_run("final tick")
            return
        # Every mode perceives the same way: others' states with seeded noise (see docs/decisions.md, Stochasticity).
        # Only the marl policy reads beyond the sensor range (its nearest others, wherever they are).
        bsms = perceive(self.vehicle_id, tick.bsms, self._perception_rng, x_sigma_m=self._noise_x_m,
                        speed_sigma_mps=self._noise_speed_mps,
                        within_m=None if run.mode == "marl" else self._sensor_range_m)
        obs = observe(
            self.vehicle_id, bsms, run.scenario.road, tick.step, tick.sim_time_s,
            sensor_range_m=self._sensor_range_m,
            # the scene grid travels only in intents: it is made when one is sent (MindAgent.on_tick's `scene`)
            with_scene=False,
        )
        self._request_region = None
        try:
            target_lane, target_speed, status, request_id = self._policy(run, tick, obs, bsms, reply_deadline)
        except Exception:  # a policy bug must not leave the conductor without a control: keep lane, slow down
            log.exception("%s: policy failed at step %d; keeping lane", self.vehicle_id, tick.step)
            target_lane, target_speed, status, request_id = obs.lane, max(0.0, obs.speed_mps - 3.0), "fallback", None
        lane, speed, info, offset_m = self._safe(obs, int(target_lane), float(target_speed))
        stats = self._stats
        stats.steps += 1
        stats.statuses[status] = stats.statuses.get(status, 0) + 1
        stats.filter_speed_reductions += int(info.speed_reduced)
        stats.filter_lane_holds += int(info.lane_held)
        stats.filter_solves += int(info.active)
        if info.lane_held:
            log.info("%s: step %d lane change to %d held back (%s too close)", self.vehicle_id, tick.step,
                     info.desired_lane, info.gate_blocker)
        directive_id = self._mind.directive_in_force(tick.step) if self._mind is not None else None
        # the policy's wish (the gate may be holding it), else a change the approved plan makes soon
        signal = turn_signal(obs.lane, int(target_lane)) or (
            self._mind.lane_change_due(obs.lane, tick.step) if self._mind is not None else 0)
        control = Control(
            run_id=run.run_id, vehicle_id=self.vehicle_id, step=tick.step, target_lane=lane,
            target_speed_mps=max(0.0, speed), status=status, request_id=request_id,
            request_region=self._request_region if request_id is not None else None, directive_id=directive_id,
            directive_complied=None if directive_id is None else not (info.speed_reduced or info.lane_held),
            turn_signal=signal, lateral_offset_m=offset_m,
        )
        bus.put_signed(self._control_pub, control, identity=self._identity, kind="control")

    def _policy(
        self, run: RunInfo, tick: Tick, obs: Observation, bsms: tuple[BSM, ...], reply_deadline: float | None = None
    ) -> tuple[int, float, VehicleStatus, str | None]:
        """The run mode's (target lane, target speed, status, request id sent this step)."""
        request_id = None
        status: VehicleStatus = "cruising"
        if self._mind is not None:
            self._check_arbiter(obs, tick.step)
            self._check_declared_outage(obs, tick)
            self._apply_replies(tick.step, reply_deadline)
            for directive in tick.directives:
                if directive.vehicle_id == self.vehicle_id:
                    log.info("%s: step %d directive %s (from step %d): %s", self.vehicle_id, tick.step,
                             directive.directive_id, directive.effective_step, directive.rationale)
                    self._mind.on_directive(directive)
            ego = next(b for b in bsms if b.vehicle_id == self.vehicle_id)
            road = run.scenario.road
            out = self._mind.on_tick(obs, tick.step, tick.sim_time_s,
                                     scene=lambda: scene_grid(ego, obs.neighbours, road))
            target_lane, target_speed, status = out.target_lane, out.target_speed_mps, out.status
            if out.request is not None and tick.arbiter_unreachable:
                # the arbiter is unreachable at this sim time: the request is lost, its answer due at k + 2 never comes
                self._unsent.add(out.request.request_id)
            elif out.request is not None:
                request_id = out.request.request_id
                bus.publish(self._session, self._keys.intent(self.vehicle_id), out.request, identity=self._identity,
                            kind="intent")
                # With several MEC regions, the arbiter of the region the vehicle is in decides (its plans reach
                # the neighbour's arbiter by handover, so a vehicle crossing a boundary keeps its plan).
                regions = run.scenario.regions
                self._request_region = regions.name_at(ego.x_m) if regions is not None else None
                arbiter_keys = Keys(self._request_region) if self._request_region is not None else self._keys
                bus.query_async(
                    self._session, arbiter_keys.arbiter_request(self.vehicle_id), out.request, Decision,
                    timeout_s=self._reply_wait_wall_s + 5.0,
                    on_reply=lambda msg, err, rid=request_id: self._on_reply(rid, msg, err),
                    signed=bus.Signed(self._identity, request_kind="request", reply_kind="decision",
                                      reply_matches=lambda d, rid=request_id: self._answers(d, rid)),
                )
        elif self._ia is not None:
            target_lane, target_speed = self._ia.act(obs)
        elif self._marl is not None:
            target_lane, target_speed = self._marl.act(obs, bsms, run.scenario.road)
        else:
            target_lane, target_speed = obs.lane, obs.speed_mps
        return int(target_lane), float(target_speed), status, request_id

    def _safe(self, obs: Observation, lane: int, speed: float) -> tuple[int, float, FilterInfo, float]:
        """The safety filter under the policy's command, and the lateral offset in the lane it keeps; should the
        filter ever fail, brake in the current lane, on its centre line."""
        assert self._filter is not None
        try:
            safe_lane, safe_speed, info = self._filter.filter(obs, lane, speed)
            return safe_lane, safe_speed, info, self._filter.lateral_offset(obs, safe_lane)
        except Exception:
            log.exception("%s: safety filter failed at step %d; braking in lane", self.vehicle_id, obs.step)
            p = self._filter.params
            braking = max(0.0, obs.speed_mps - p.speed_tau_s * p.max_decel_mps2)
            return obs.lane, braking, FilterInfo(desired_lane=lane, desired_speed_mps=speed, speed_reduced=True), 0.0

    def _check_arbiter(self, obs: Observation, step: int) -> None:
        """Deliver an arbiter loss (liveliness gone) to the state machine once, at the next step."""
        assert self._mind is not None
        with self._alive_lock:
            losses = self._arbiter_losses
        if losses == self._losses_seen:
            return
        self._losses_seen = losses
        if self._mind.on_arbiter_lost(obs, step):
            log.warning("%s: step %d arbiter gone: fallback", self.vehicle_id, step)

    def _check_declared_outage(self, obs: Observation, tick: Tick) -> None:
        """A declared outage begins at this tick: the same as a lost arbiter, at exactly this step."""
        assert self._mind is not None
        starts = tick.arbiter_unreachable and not self._declared_down
        self._declared_down = tick.arbiter_unreachable
        if starts and self._mind.on_arbiter_lost(obs, tick.step):
            log.warning("%s: step %d arbiter unreachable (declared outage): fallback", self.vehicle_id, tick.step)

    def _apply_replies(self, step: int, deadline: float | None = None) -> None:
        """Hand arrived replies to the state machine; block for one that is due so timing never matters.

        The wait ends at `deadline` (time.monotonic()), by default `reply_wait_wall_s` from now: vehicles that
        share a thread share the tick's deadline, so their waits never add up."""
        assert self._mind is not None
        due = self._mind.pending_request_needing_reply(step)
        with self._alive_lock:
            gone = self._arbiter_gone or self._declared_down or due in self._unsent
        with self._reply_cond:
            if due is not None and due not in self._replies and not gone:
                wait_s = self._reply_wait_wall_s if deadline is None else max(0.0, deadline - time.monotonic())
                self._reply_cond.wait_for(lambda: due in self._replies, timeout=wait_s)
            arrived = sorted(self._replies.items())
            self._replies.clear()
        for request_id, (decision, error) in arrived:
            if decision is not None:
                self._mind.on_decision(decision)
            else:
                log.warning("%s: no usable reply to %s (%s): fallback", self.vehicle_id, request_id,
                            error or "no reply")
                self._mind.on_reply_timeout(request_id)
        if due is not None and self._mind.pending_request_needing_reply(step) == due:
            log.warning("%s: reply to %s not received within %.1f s wall%s: fallback", self.vehicle_id, due,
                        self._reply_wait_wall_s, " (arbiter gone)" if gone else "")
            self._mind.on_reply_timeout(due)

    # --- MARL hook -----------------------------------------------------------------------------------------

    def _load_marl_module(self) -> Any:
        """Import `vehicle_agent.marl_policy` once (it pulls in torch, which takes seconds); None if missing."""
        with self._marl_lock:
            if self._marl_module is None and self._marl_error is None:
                try:
                    self._marl_module = importlib.import_module(f"{__package__}.marl_policy")
                except Exception as exc:  # missing module, missing torch, broken weights: say so, keep lane
                    self._marl_error = f"{type(exc).__name__}: {exc}"
            return self._marl_module

    def _make_marl_policy(self, goal: Goal) -> Any:
        module = self._load_marl_module()
        if module is None:
            log.error("%s: marl mode but the MARL policy is unavailable (%s); keeping lane", self.vehicle_id,
                      self._marl_error)
            return None
        try:
            return module.MarlPolicy.load(goal)
        except Exception:
            log.exception("%s: could not load the MARL policy; keeping lane", self.vehicle_id)
            return None
