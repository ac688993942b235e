"""MIND-CAVs vehicle side: the execute-after-approval state machine around planner, executor and governor.

The same machine serves `mind` (the arbiter decides by priority and may revise) and `fcfs` (the arbiter decides in
arrival order without revision; a NACKed vehicle retries after a back-off with seeded jitter).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import asdict, dataclass

from mindcavs_proto import (
    LANE_CHANGE_S,
    Constraints,
    Decision,
    Directive,
    Goal,
    Intent,
    IntentRequest,
    Observation,
    Plan,
    PlanPrimitive,
    PriorityClass,
    RoadSpec,
    SceneGrid,
    VehicleStatus,
)

from .executor import PlanExecutor
from .lanes import lane_available
from .longitudinal import DEFAULT_GOVERNOR, FALLBACK_GOVERNOR, PLAN_GOVERNOR, GovernorParams, governed_speed
from .planner import (
    DEFAULT_CONSTRAINTS,
    SPEED_ADJUST_MPS,
    drivable,
    gap_seeking_speed,
    goal_lane,
    goal_satisfied,
    propose,
)
from .safety_filter import DEFAULT_FILTER

# [s] a planned lane change is signalled this long before it is due (drivers signal about 3 s ahead; a follower at
# 11 m/s drops back the ~7 m a change needs in about that time at the filter's courtesy rate)
SIGNAL_LEAD_S = 3.0
FALLBACK_SLOWDOWN_MPS = 3.0  # [m/s] fallback drives this much below cruise (paper §IV-A: "reduce speed")
# After a NACK (seek_gap_after_nack), the next request is a keep-lane speed change for SEEK_HOLD_S, away from the
# nearest vehicle the NACK named (else toward the local gap-opening speed):
# vehicles that block each other at equal speeds are otherwise NACKed for ever, since a plan that is never
# approved never changes where anyone is. It is negotiated like any plan, so the others' predictions hold.
# With neither to aim for, it drifts NACK_DRIFT_MPS off cruise in a seeded random direction.
NACK_DRIFT_MPS = SPEED_ADJUST_MPS / 2
SEEK_HOLD_S = 3.0
REPLAN_LEAD_S = 1.0  # [s] a plan that stops short of the goal is followed up this long before it ends
# [s] a lane change that has not begun this long after the arbiter's occupancy model starts it (the lateral gate held
# it: the new lane was not as predicted) is given up: started later, it would cut into space the arbiter has since
# planned for someone else
LATE_CHANGE_S = 1.0
LANE_CENTRED_M = 0.5  # [m] lateral offset from the lane centre under which a change has not begun
CLEARANCE_SHIFT_M = DEFAULT_FILTER.clearance_shift_m  # [m] a vehicle keeping its lane may drive this far off centre
_EPS = 1e-9


@dataclass(frozen=True)
class AgentOutput:
    """What the agent does at one step: low-level targets, its status, and a request to send (if any)."""

    target_lane: int
    target_speed_mps: float
    status: VehicleStatus
    request: IntentRequest | None = None


@dataclass
class AgentCounters:
    """Per-run counts for telemetry and logs."""

    requests: int = 0
    acks: int = 0
    revised_plans: int = 0
    nacks: int = 0
    reply_timeouts: int = 0
    late_decisions: int = 0  # decisions whose modelled latency exceeded delta_max (treated as timeouts)
    stale_decisions: int = 0  # decisions for no pending request (wrong run, duplicate, after a timeout)
    fallbacks: int = 0  # entries into the fallback policy
    fallback_steps: int = 0
    horizon_overruns: int = 0  # approved plans that ended with the goal still unmet
    arbiter_losses: int = 0  # times the arbiter's liveliness disappeared while this vehicle depended on it
    plans_started: int = 0
    plans_completed: int = 0
    plans_aborted: int = 0  # approved plans cut short because the arbiter went away
    plans_abandoned: int = 0  # approved plans dropped because the vehicle fell two lanes behind their schedule
    directives: int = 0  # yields the arbiter asked of this vehicle for another's request (joint revision)

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain mapping."""
        return asdict(self)


@dataclass
class _Pending:
    request: IntentRequest
    submitted_step: int
    deadline_step: int  # the latest effective step an in-time answer (latency <= delta_max) can have
    decision: Decision | None = None
    timed_out: bool = False
    seek: bool = False  # a gap-seeking speed change (_seek_proposal), not a goal-directed plan

    @property
    def request_id(self) -> str:
        return self.request.request_id

    @property
    def earliest_effect_step(self) -> int:
        # The arbiter decides at k + 1 at the earliest and its answer applies from k + 2 at the earliest; nothing
        # that arrives earlier may change behaviour sooner, or thread timing would leak into the run.
        return self.submitted_step + 2


class MindAgent:
    """Execute-after-approval (paper §IV-A, §V): propose (I, P, o), keep the old plan while waiting, execute
    only what the edge approved, and fall back to a conservative policy when the answer does not come in time.

    Proposals are direct (planner default): the goal-directed plan at the cruise speed; conflicts are the edge's
    to resolve. With `open_gap_after_nack=True` (fcfs: that arbiter never revises, so a conflicting direct plan
    would be NACKed for ever) every proposal after a NACK lets the planner add a local gap-opening phase first.
    Behaviour at a step is one of: the approved plan's active primitive, lane and speed exactly as
    approved ("executing"; revised plans with holds, yields and speed changes included), keep lane at the
    governor's speed ("cruising"), or keep lane `FALLBACK_SLOWDOWN_MPS` below cruise with a wider headway
    ("fallback"). The status is "awaiting_approval" while a request is pending, unless the vehicle is in
    fallback (it stays there until a valid answer arrives). Cruising and fallback speeds go through the shared
    governor; an approved plan keeps its speeds unless a leader drives slower than predicted (`PLAN_GOVERNOR`, the
    arbiter's headway), and the node's safety filter is under everything.

    Time is the simulation step; every transition happens at a step that depends only on the step a request
    was submitted at and on the decision's contents, never on when a reply was delivered:
    - a decision applies from max(effective_step, k + 2) for a request of step k;
    - NACK: the pending request is dropped (an approved plan still running goes on), retry after back-off;
    - a decision with modelled_latency_s > delta_max_s: fallback from the step an answer with latency
      delta_max_s would have applied (k + 1 + round(delta_max_s / dt_s)), retry after back-off;
    - no answer by k + 2 (`on_reply_timeout`, or nothing delivered at all): fallback from k + 2;
      a timeout while an approved plan is still running does not cut that plan short: fallback follows it;
    - an approved plan that ends with the goal unmet: fallback (it overran its horizon), retry after back-off.
      A plan that was never meant to reach the goal (e.g. a revision that only yields) is followed up by a new
      request REPLAN_LEAD_S before it ends instead.
    - the arbiter's liveliness disappears (`on_arbiter_lost`): a vehicle that depends on it (something pending,
      a plan running, or its goal unmet) drops both and falls back at once, then retries after the back-off.
    A request is created when the goal is unmet, nothing is pending, no plan is running (or the running one
    stops short of the goal and is about to end) and the back-off has passed. Once the back-off has passed
    with nothing to ask for (goal met, or nothing plannable), fallback ends and the vehicle cruises.

    Retry back-off after a NACK, a timeout, a late decision, a horizon overrun or a lost arbiter is
    `retry_backoff_s` plus a jitter drawn uniformly from [0, `retry_jitter_s`] by a generator seeded from the
    run seed and the vehicle id (`reset(run_id, seed)`), so vehicles NACKed together do not retry in lock-step
    and the same seed gives the same retries.
    """

    def __init__(
        self,
        vehicle_id: str,
        goal: Goal,
        road: RoadSpec,
        dt_s: float,
        *,
        delta_max_s: float = 1.0,
        retry_backoff_s: float = 1.0,
        retry_jitter_s: float = 0.0,
        open_gap_after_nack: bool = False,
        seek_gap_after_nack: bool = False,
        constraints: Constraints = DEFAULT_CONSTRAINTS,
        priority_class: PriorityClass = "normal",
        cruise_speed_mps: float | None = None,
        governor: GovernorParams = DEFAULT_GOVERNOR,
        fallback_governor: GovernorParams = FALLBACK_GOVERNOR,
    ) -> None:
        if dt_s <= 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.vehicle_id = vehicle_id
        self.goal = goal
        self.road = road
        self.dt_s = dt_s
        self.delta_max_s = delta_max_s
        self.retry_backoff_s = retry_backoff_s
        if retry_jitter_s < 0:
            raise ValueError(f"retry_jitter_s must not be negative, got {retry_jitter_s}")
        self.retry_jitter_s = retry_jitter_s
        self.open_gap_after_nack = open_gap_after_nack
        self.seek_gap_after_nack = seek_gap_after_nack
        self.constraints = constraints
        self.priority_class: PriorityClass = priority_class
        self.governor = governor
        self.fallback_governor = fallback_governor
        self._configured_cruise_mps = cruise_speed_mps
        self._backoff_steps = max(1, int(round(retry_backoff_s / dt_s + _EPS)))
        self._deadline_steps = max(2, 1 + int(round(delta_max_s / dt_s + _EPS)))
        self._run_id: str | None = None
        self._rng = random.Random(0)
        self._drift_rng = random.Random(0)
        self._reset_state()

    def _reset_state(self) -> None:
        self.counters = AgentCounters()
        self._cruise_mps: float | None = self._configured_cruise_mps
        self._pending: _Pending | None = None
        self._executor: PlanExecutor | None = None
        self._fallback = False
        self._retry_at_step = 0
        self._last_status: VehicleStatus = "cruising"
        self._seek_drift_mps: float | None = None  # set by a NACK (seek_gap_after_nack), used by the next request
        self._seek_away_from: tuple[str, ...] = ()  # the vehicles that NACK named
        # +1 (pull ahead) or -1 (drop back): chosen at the first NACK of a goal, kept until a goal-directed plan
        # is approved, so the vehicle sweeps along the traffic instead of dithering between two blockers
        self._seek_direction: int | None = None
        self._directive: Directive | None = None  # a yield asked of this vehicle, until its effective step
        self._directive_running: str | None = None  # the id of the directive the executor runs

    # --- inputs ------------------------------------------------------------------------------------------------

    def reset(self, run_id: str, seed: int = 0) -> None:
        """Start a run: forget plans, requests, counters and the cruise speed of any previous run.

        The retry jitter generator is seeded from (`seed`, vehicle id): string seeding is hashed with SHA-512 by
        `random`, so it is stable across processes (unlike `hash()`).
        """
        self._run_id = run_id
        self._rng = random.Random(f"{seed}:{self.vehicle_id}:retry")
        self._drift_rng = random.Random(f"{seed}:{self.vehicle_id}:drift")
        self._reset_state()

    def on_tick(
        self, obs: Observation, step: int, sim_time_s: float, *, scene: Callable[[], SceneGrid] | None = None
    ) -> AgentOutput:
        """Decide this step's targets (and maybe a request to send), from the observation and what is known.

        `scene`, if given, makes the scene grid of an `obs` built without one: called only when a request is
        sent (the grid travels in the intent; nothing else here reads it).
        """
        if self._run_id is None:
            raise RuntimeError("MindAgent.reset(run_id) must be called before on_tick")
        if self._cruise_mps is None:
            self._cruise_mps = min(self.road.speed_limit_mps, self.constraints.max_speed_mps, max(0.0, obs.speed_mps))
        self._resolve_pending(step)
        self._adopt_directive(step)
        self._finish_plan(obs, step)
        request = self._maybe_request(obs, step, sim_time_s, scene)
        lane, speed, status = self._command(obs, step)
        self._last_status = status
        return AgentOutput(target_lane=lane, target_speed_mps=speed, status=status, request=request)

    def pending_request_needing_reply(self, step: int) -> str | None:
        """Id of the pending request whose answer must be known before acting at `step`, else None.

        That is a request submitted at step k with step >= k + 2 and neither a decision nor a timeout yet.
        """
        p = self._pending
        if p is None or p.decision is not None or p.timed_out or step < p.earliest_effect_step:
            return None
        return p.request_id

    def on_decision(self, decision: Decision) -> None:
        """Take the arbiter's answer to the pending request; it applies from its effective step (see class doc)."""
        p = self._pending
        if (
            p is None
            or decision.request_id != p.request_id
            or decision.run_id != self._run_id
            or p.decision is not None
            or p.timed_out
        ):
            self.counters.stale_decisions += 1
            return
        p.decision = decision

    def on_directive(self, directive: Directive) -> None:
        """A yield the arbiter asked of this vehicle (listed by a tick); it is executed from its effective step.

        It is an approved plan like any other: from `effective_step` it replaces whatever runs (the arbiter put
        it into D in place of this vehicle's plan, and refuses this vehicle's requests until then).
        """
        if directive.vehicle_id != self.vehicle_id or directive.run_id != self._run_id:
            self.counters.stale_decisions += 1
            return
        self._directive = directive

    def lane_change_due(self, lane: int, step: int) -> int:
        """Direction of a lane change the running plan makes from `lane` within `SIGNAL_LEAD_S` of `step`, else 0:
        what the turn signal shows, so that a follower in that lane can open the gap before the change is due."""
        ex = self._executor
        if ex is None or self._fallback:
            return 0
        return ex.lane_change_due(step, lane, int(round(SIGNAL_LEAD_S / self.dt_s + _EPS)))

    def directive_in_force(self, step: int) -> str | None:
        """The id of the directive being executed at `step`, if the running plan is one."""
        ex = self._executor
        if self._directive_running is None or ex is None or not ex.started(step) or ex.done(step):
            return None
        return self._directive_running

    def _adopt_directive(self, step: int) -> None:
        d = self._directive
        if d is None or step < d.effective_step:
            return
        self._directive = None
        self._executor = PlanExecutor(d.approved_plan, d.effective_step, self.dt_s)
        self._directive_running = d.directive_id
        self._fallback = False
        self.counters.directives += 1
        self.counters.plans_started += 1

    def on_arbiter_lost(self, obs: Observation, step: int) -> bool:
        """The arbiter's liveliness token disappeared: fall back now if this vehicle depends on the arbiter.

        It does when a request is pending, a plan is running or its goal is unmet; a keep-lane vehicle with
        nothing to ask is left alone. Returns whether the agent fell back.
        """
        depends = (
            self._pending is not None or self._executor is not None or not goal_satisfied(self.goal, obs, self.road)
        )
        if not depends:
            return False
        self.counters.arbiter_losses += 1
        if self._pending is not None:
            self._pending = None
            self.counters.reply_timeouts += 1
        if self._executor is not None:
            self._executor = None
            self.counters.plans_aborted += 1
        self._enter_fallback(step)
        return True

    def on_reply_timeout(self, request_id: str) -> None:
        """No usable answer to `request_id` came in time: fallback from k + 2 (ignored for other ids)."""
        p = self._pending
        if p is not None and p.request_id == request_id and p.decision is None:
            p.timed_out = True

    # --- read-outs ---------------------------------------------------------------------------------------------

    @property
    def run_id(self) -> str | None:
        """The run the agent was last reset for."""
        return self._run_id

    @property
    def status(self) -> VehicleStatus:
        """Status reported at the last step."""
        return self._last_status

    @property
    def pending_request_id(self) -> str | None:
        """Id of the request awaiting its decision, if any."""
        return None if self._pending is None else self._pending.request_id

    @property
    def executor(self) -> PlanExecutor | None:
        """The approved plan being executed, if any."""
        return self._executor

    @property
    def in_fallback(self) -> bool:
        """Whether the fallback policy is active."""
        return self._fallback

    @property
    def cruise_speed_mps(self) -> float | None:
        """Speed kept when cruising: given at construction, else the first observed speed (within the limit)."""
        return self._cruise_mps

    # --- transitions -------------------------------------------------------------------------------------------

    def _retry_steps(self) -> int:
        """Back-off before the next request, in steps: the fixed part plus the seeded jitter."""
        if self.retry_jitter_s <= 0:
            return self._backoff_steps
        jitter_s = self._rng.uniform(0.0, self.retry_jitter_s)
        return self._backoff_steps + int(round(jitter_s / self.dt_s + _EPS))

    def _enter_fallback(self, step: int) -> None:
        if not self._fallback:
            self.counters.fallbacks += 1
        self._fallback = True
        self._retry_at_step = step + self._retry_steps()

    def _resolve_pending(self, step: int) -> None:
        p = self._pending
        if p is None:
            return
        if p.decision is None and not p.timed_out and step >= p.earliest_effect_step:
            # The node delivers the answer (or a timeout) before this tick; if it did neither, do not wait for ever
            p.timed_out = True
        if p.timed_out:
            if step >= p.earliest_effect_step:
                self._pending = None
                self.counters.reply_timeouts += 1
                self._enter_fallback(step)
            return
        decision = p.decision
        if decision is None:
            return
        if decision.modelled_latency_s > self.delta_max_s + _EPS:
            if step >= p.deadline_step:
                self._pending = None
                self.counters.late_decisions += 1
                self._enter_fallback(step)
            return
        apply_step = max(decision.effective_step, p.earliest_effect_step)
        if step < apply_step:
            return
        self._pending = None
        if decision.kind == "NACK":
            self.counters.nacks += 1
            if p.seek and self._seek_direction is not None:
                self._seek_direction = -self._seek_direction  # the sweep cannot go on this way
            self._fallback = False  # a valid answer ends fallback; a still-running approved plan goes on
            self._retry_at_step = apply_step + self._retry_steps()
            if self.seek_gap_after_nack:
                self._seek_drift_mps = self._drift_rng.choice((-NACK_DRIFT_MPS, NACK_DRIFT_MPS))
                self._seek_away_from = decision.verdict.conflicts_with
            return
        self._seek_drift_mps = None
        if not p.seek:
            self._seek_direction = None  # a goal-directed plan was approved: the next NACK chooses afresh
        elif decision.kind == "PLAN" and self._seek_direction is not None:
            self._seek_direction = -self._seek_direction  # the arbiter had to change the sweep: it is blocked
        if decision.kind == "ACK":
            self.counters.acks += 1
        else:
            self.counters.revised_plans += 1
        assert decision.approved_plan is not None
        self._executor = PlanExecutor(decision.approved_plan, apply_step, self.dt_s)
        self._directive_running = None
        self._fallback = False
        self.counters.plans_started += 1

    def _finish_plan(self, obs: Observation, step: int) -> None:
        ex = self._executor
        if ex is None:
            return
        active = ex.primitive(step)
        if active is not None and abs(active.target_lane - obs.lane) > 1:
            # Two lanes short of where the plan is by now (the filter held a change back): the occupancy the arbiter
            # validated is not what is happening, so the rest of the plan is not safe to follow. Fall back and ask
            # again from where the vehicle really is.
            self._executor = None
            self.counters.plans_abandoned += 1
            self._enter_fallback(step)
            return
        if active is not None and self._change_is_late(ex, obs, step):
            self._executor = None
            self.counters.plans_abandoned += 1
            self._enter_fallback(step)
            return
        if not ex.done(step):
            return
        self._executor = None
        self.counters.plans_completed += 1
        if goal_satisfied(self.goal, obs, self.road):
            return
        if ex.plan.primitives[-1].target_lane == goal_lane(self.goal, self.road):
            # Meant to reach the goal and did not within its horizon: paper §IV-A says fall back
            self.counters.horizon_overruns += 1
            self._enter_fallback(step)

    def _change_is_late(self, ex: PlanExecutor, obs: Observation, step: int) -> bool:
        """The active primitive's lane change should have begun `LATE_CHANGE_S` ago and the vehicle is still
        centred in its lane (the occupancy model starts a change at its primitive, or when the one before ends)."""
        index = ex.primitive_index(step)
        if index is None or ex.plan.primitives[index].target_lane == obs.lane:
            return False
        starts = ex.primitive_start_steps
        begin = starts[index]
        if index > 0:
            begin = max(begin, starts[index - 1] + int(round(LANE_CHANGE_S / self.dt_s + _EPS)))
        # (a vehicle keeping its lane may drive up to the filter's clearance shift off the centre line)
        centred = abs(obs.y_m - (obs.lane - 1) * self.road.lane_width_m) < LANE_CENTRED_M + CLEARANCE_SHIFT_M
        return centred and step - begin >= int(round(LATE_CHANGE_S / self.dt_s + _EPS))

    def _may_replan_during(self, ex: PlanExecutor, obs: Observation, step: int) -> bool:
        """A running plan is followed up early only if it stops short of the goal and only holds the lane now."""
        remaining = ex.remaining_primitives(step)
        return (
            ex.plan.primitives[-1].target_lane != goal_lane(self.goal, self.road)
            and all(p.target_lane == obs.lane for p in remaining)
            and ex.remaining_s(step) <= REPLAN_LEAD_S + _EPS
        )

    def _maybe_request(
        self, obs: Observation, step: int, sim_time_s: float, scene: Callable[[], SceneGrid] | None = None
    ) -> IntentRequest | None:
        if self._pending is not None or step < self._retry_at_step:
            return None
        if goal_satisfied(self.goal, obs, self.road):
            # Nothing left to negotiate (e.g. the lane was reached just after a plan overran): waiting in fallback
            # for an answer that will never be asked for would slow the vehicle for the rest of the run.
            self._fallback = False
            return None
        if self._executor is not None and not self._may_replan_during(self._executor, obs, step):
            return None
        proposal = self._seek_proposal(obs) if self._seek_drift_mps is not None else None
        self._seek_drift_mps = None  # one speed change per NACK; the request after it is goal-directed again
        seek = proposal is not None
        proposal = proposal or propose(
            self.goal,
            obs,
            self.road,
            self.constraints,
            self.priority_class,
            cruise_speed_mps=self._cruise_mps,
            dt_s=self.dt_s,
            # mind: always direct, the arbiter resolves conflicts (paper §V-B); fcfs: direct until NACKed
            open_gap=self.open_gap_after_nack and self.counters.nacks > 0,
        )
        if proposal is None:
            # Nothing plannable now (e.g. the exit was missed): cruise rather than fall back, and look again later
            self._fallback = False
            self._retry_at_step = step + self._backoff_steps
            return None
        intent, plan = proposal
        # Only what can be driven from here: a slowed (or stopped) vehicle asks for a ramp, not for cruise speed
        # at once, which the arbiter refuses as infeasible every time it is asked
        plan = drivable(plan, obs.speed_mps, self.constraints, self.dt_s)
        assert self._run_id is not None
        request = IntentRequest(
            request_id=f"{self._run_id}:{self.vehicle_id}:{step}",
            run_id=self._run_id,
            vehicle_id=self.vehicle_id,
            step=step,
            sim_time_s=sim_time_s,
            intent=intent,
            plan=plan,
            observation=obs if scene is None else obs.model_copy(update={"scene": scene()}),
        )
        self._pending = _Pending(
            request=request, submitted_step=step, deadline_step=step + self._deadline_steps, seek=seek
        )
        self.counters.requests += 1
        return request

    def _seek_proposal(self, obs: Observation) -> tuple[Intent, Plan] | None:
        """Keep lane at the speed that opens a gap toward the goal (or a seeded drift) for SEEK_HOLD_S."""
        assert self._seek_drift_mps is not None
        cruise = self._cruise_mps or 0.0
        limit = min(self.road.speed_limit_mps, self.constraints.max_speed_mps)
        # Away from the nearest vehicle the first NACK named: drop back behind one ahead, pull ahead of one behind.
        # Later NACKs of the same goal keep that direction: between two blockers (one behind in the goal lane, one
        # ahead in a lane on the way) "away from the nearest" flips at every NACK, and the vehicle dithered in
        # place for the rest of the run (S4); a steady sweep passes every gap there is.
        named = [b for b in obs.neighbours if b.vehicle_id in self._seek_away_from]
        if named:
            if self._seek_direction is None:
                nearest = min(named, key=lambda b: (abs(b.x_m - obs.x_m), b.vehicle_id))
                self._seek_direction = -1 if nearest.x_m > obs.x_m else 1
            seek: float | None = cruise + self._seek_direction * SPEED_ADJUST_MPS
        else:
            seek = gap_seeking_speed(self.goal, obs, self.road, self.constraints, cruise, self.dt_s)
        speed = min(limit, max(0.0, seek if seek is not None else cruise + self._seek_drift_mps))
        if abs(speed - obs.speed_mps) < 0.5:
            return None  # at the limit or standing: a speed change cannot open anything; ask for the goal again
        plan = Plan(primitives=(PlanPrimitive(target_lane=obs.lane, speed_mps=speed, hold_s=SEEK_HOLD_S),))
        intent = Intent(goal=self.goal, maneuver="adjust_speed", horizon_s=SEEK_HOLD_S, constraints=self.constraints,
                        priority_class=self.priority_class)
        return intent, plan

    def _command(self, obs: Observation, step: int) -> tuple[int, float, VehicleStatus]:
        cruise = self._cruise_mps or 0.0
        pending = self._pending is not None
        targets = self._executor.targets(step) if self._executor is not None else None
        if targets is not None:
            lane, speed = targets
            if not lane_available(lane, obs.x_m, self.road):
                # Behind the plan's schedule for the exit (the governor was slower than planned): the exit lane
                # is not beside us yet, so wait in the rightmost lane instead of steering into nothing.
                lane = min(lane, self.road.lanes_count)
            status: VehicleStatus = "awaiting_approval" if pending else "executing"
            # As approved (the arbiter validated this speed), but never closing on a leader, in this lane or the
            # one being entered, that drives slower than the arbiter predicted; the safety filter is still below
            speed = min(speed, governed_speed(obs, self.road, speed, lane, params=PLAN_GOVERNOR))
            return lane, speed, status
        if self._fallback:
            self.counters.fallback_steps += 1
            desired = max(0.0, cruise - FALLBACK_SLOWDOWN_MPS)
            return obs.lane, governed_speed(obs, self.road, desired, params=self.fallback_governor), "fallback"
        status = "awaiting_approval" if pending else "cruising"
        return obs.lane, governed_speed(obs, self.road, cruise, params=self.governor), status
