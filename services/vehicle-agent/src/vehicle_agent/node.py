"""Agent node: turns ticks into controls over Zenoh, and talks to the arbiter (thin adapter over domain/)."""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

import zenoh
from mindcavs_proto import (
    Control,
    Decision,
    Goal,
    Keys,
    RunInfo,
    Tick,
    parse_goal_phrase,
)
from mindcavs_proto import bus

from .domain.ia import IsolatedAutonomyPolicy
from .domain.mind import MindAgent
from .domain.perception import observe

log = logging.getLogger("vehicle_agent")


class AgentNode:
    """One vehicle: a worker thread handles ticks in order; Zenoh callbacks only enqueue."""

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
    ) -> None:
        self._session = session
        self._keys = keys
        self.vehicle_id = vehicle_id
        self._goal_override: Goal | None = parse_goal_phrase(goal_override) if goal_override else None
        self._delta_max_s = delta_max_s
        self._reply_wait_wall_s = reply_wait_wall_s
        self._sensor_range_m = sensor_range_m
        self._ticks: queue.Queue[Tick | None] = queue.Queue()
        self._replies: dict[str, tuple[Any, Exception | None]] = {}
        self._reply_cond = threading.Condition()
        self._run: RunInfo | None = None
        self._mind: MindAgent | None = None
        self._ia: IsolatedAutonomyPolicy | None = None
        self._control_pub = session.declare_publisher(keys.control(vehicle_id))
        self._worker = threading.Thread(target=self._work, name=f"agent-{vehicle_id}", daemon=True)
        self._worker.start()
        self._subscriber = bus.subscribe(session, keys.tick(), Tick, lambda tick, _key: self._ticks.put(tick))

    def close(self) -> None:
        self._subscriber.undeclare()
        self._ticks.put(None)
        self._worker.join(timeout=5)
        self._control_pub.undeclare()

    # --- worker thread -----------------------------------------------------------------------

    def _work(self) -> None:
        while (tick := self._ticks.get()) is not None:
            try:
                self._handle_tick(tick)
            except Exception:  # a bug in one step must not silence the vehicle for the rest of the run
                log.exception("%s: failed to handle tick %d", self.vehicle_id, tick.step)

    def _start_run(self, run: RunInfo) -> None:
        self._run = run
        with self._reply_cond:
            self._replies.clear()
        scenario = run.scenario
        spec = scenario.vehicle(self.vehicle_id)
        goal = self._goal_override or spec.goal
        self._mind = None
        self._ia = None
        if run.mode == "ia":
            self._ia = IsolatedAutonomyPolicy(self.vehicle_id, goal, scenario.road)
        elif run.mode == "mind":
            self._mind = MindAgent(
                self.vehicle_id, goal, scenario.road, scenario.dt_s,
                delta_max_s=self._delta_max_s, priority_class=spec.priority_class,
            )
            self._mind.reset(run.run_id)
        else:
            log.error("%s: mode %r is not built; keeping lane", self.vehicle_id, run.mode)
        log.info("%s: run %s (%s), goal %s", self.vehicle_id, run.run_id, run.mode, goal.model_dump())

    def _handle_tick(self, tick: Tick) -> None:
        if tick.run is not None:
            if not any(v.vehicle_id == self.vehicle_id for v in tick.run.scenario.vehicles):
                self._run = None
                return
            self._start_run(tick.run)
        run = self._run
        if run is None or tick.run_id != run.run_id or tick.final:
            return
        obs = observe(
            self.vehicle_id, tick.bsms, run.scenario.road, tick.step, tick.sim_time_s,
            sensor_range_m=self._sensor_range_m,
        )
        request_id = None
        if self._mind is not None:
            self._apply_replies(tick.step)
            out = self._mind.on_tick(obs, tick.step, tick.sim_time_s)
            target_lane, target_speed, status = out.target_lane, out.target_speed_mps, out.status
            if out.request is not None:
                request_id = out.request.request_id
                bus.publish(self._session, self._keys.intent(self.vehicle_id), out.request)
                bus.query_async(
                    self._session, self._keys.arbiter_request(self.vehicle_id), out.request, Decision,
                    timeout_s=self._reply_wait_wall_s + 5.0,
                    on_reply=lambda msg, err, rid=request_id: self._on_reply(rid, msg, err),
                )
        elif self._ia is not None:
            target_lane, target_speed = self._ia.act(obs)
            status = "cruising"
        else:
            target_lane, target_speed, status = obs.lane, obs.speed_mps, "cruising"
        control = Control(
            run_id=run.run_id, vehicle_id=self.vehicle_id, step=tick.step, target_lane=target_lane,
            target_speed_mps=max(0.0, float(target_speed)), status=status, request_id=request_id,
        )
        self._control_pub.put(control.model_dump_json())

    def _apply_replies(self, step: int) -> None:
        """Hand arrived replies to the state machine; block for one that is due so timing never matters."""
        assert self._mind is not None
        due = self._mind.pending_request_needing_reply(step)
        with self._reply_cond:
            if due is not None and due not in self._replies:
                self._reply_cond.wait_for(lambda: due in self._replies, timeout=self._reply_wait_wall_s)
            arrived = sorted(self._replies.items())
            self._replies.clear()
        for request_id, (decision, error) in arrived:
            if decision is not None:
                self._mind.on_decision(decision)
            else:
                log.warning("%s: no usable reply to %s (%s): fallback", self.vehicle_id, request_id,
                            error or "timeout")
                self._mind.on_reply_timeout(request_id)
        if due is not None and self._mind.pending_request_needing_reply(step) == due:
            log.warning("%s: reply to %s not received within %.1f s wall: fallback", self.vehicle_id, due,
                        self._reply_wait_wall_s)
            self._mind.on_reply_timeout(due)

    def _on_reply(self, request_id: str, decision: Any, error: Exception | None) -> None:
        with self._reply_cond:
            self._replies[request_id] = (decision, error)
            self._reply_cond.notify_all()
