"""Rules-based intent/plan generator: the goal-directed plan, one lane-change primitive per lane (paper §V-A)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from mindcavs_proto import (
    MAX_ACCEL_MPS2,
    Constraints,
    Goal,
    Intent,
    KeepLaneGoal,
    Maneuver,
    Observation,
    Plan,
    PlanPrimitive,
    PriorityClass,
    ReachLaneGoal,
    RoadSpec,
    TakeExitGoal,
)
from mindcavs_proto.intent import MAX_PLAN_PRIMITIVES

from .lanes import (
    DEFAULT_GAP,
    LANE_CHANGE_S,
    VEHICLE_LENGTH_M,
    GapParams,
    PredictedBody,
    exit_entry_window_m,
    gap_check_states,
    lane_available,
    valid_lane,
    vehicles_in_lanes,
)

CRUISE_HOLD_S = 2.0  # [s] final primitive in the goal lane: slack for the last lane change to settle
SPEED_ADJUST_MPS = 10 / 3.6  # [m/s] how much faster/slower the ego drives to open a gap beside a neighbour
MAX_GAP_OPEN_S = 10.0  # [s] longest gap-opening phase worth proposing; beyond it the arbiter may revise
MIN_GAP_OPEN_S = 1.0  # [s] a gap-opening phase long enough for the speed change to be feasible
MAX_HOLD_S = 60.0  # [s] longest wait in the rightmost lane for the exit that the planner looks ahead
# [s] longest wait in the rightmost lane that one plan commits to: a farther exit is planned in stages (the
# vehicle re-plans before the plan ends). A long time-based hold goes stale as soon as anything changes the
# speed — e.g. a revision that speeds up to open a gap would carry the vehicle to the end of the exit lane.
PLAN_HOLD_LOOKAHEAD_S = 6.0
PLANNER_ACCEL_LIMIT_MPS2 = MAX_ACCEL_MPS2  # [m/s^2] world's bound; prediction uses the smaller of it and the intent's
_EPS = 1e-9
DEFAULT_CONSTRAINTS = Constraints()


def goal_lane(goal: Goal, road: RoadSpec) -> int | None:
    """The lane that satisfies `goal` (the exit lane for take_exit), or None for keep_lane / an impossible goal."""
    if isinstance(goal, ReachLaneGoal):
        return goal.target_lane(road.lanes_count)
    if isinstance(goal, TakeExitGoal):
        return road.exit_lane
    return None


def goal_satisfied(goal: Goal, obs: Observation, road: RoadSpec) -> bool:
    """Whether `goal` holds for the ego now: keep_lane always, otherwise the reported lane is the goal lane."""
    if isinstance(goal, KeepLaneGoal):
        return True
    return obs.lane == goal_lane(goal, road)


@dataclass(frozen=True)
class _Kinematics:
    """Accel-limited speed tracking, integrated like the arbiter's occupancy model (trapezoid per step)."""

    accel_mps2: float
    decel_mps2: float
    dt_s: float

    def advance(self, x_m: float, v_mps: float, target_mps: float, duration_s: float) -> tuple[float, float]:
        for _ in range(_steps(duration_s, self.dt_s)):
            x_m, v_mps = self.step(x_m, v_mps, target_mps)
        return x_m, v_mps

    def step(self, x_m: float, v_mps: float, target_mps: float) -> tuple[float, float]:
        dv = min(max(target_mps - v_mps, -self.decel_mps2 * self.dt_s), self.accel_mps2 * self.dt_s)
        v_next = v_mps + dv
        return x_m + 0.5 * (v_mps + v_next) * self.dt_s, v_next


def _steps(duration_s: float, dt_s: float) -> int:
    # The epsilon keeps 0.30000000000000004 / 0.1 from becoming 4 steps
    return int(round(duration_s / dt_s + _EPS))


def _on_grid(duration_s: float, dt_s: float) -> float:
    """Round a duration up to a whole number of steps (plans are executed on the step grid)."""
    return round(math.ceil(duration_s / dt_s - _EPS) * dt_s, 6)


def predict_primitive_starts(
    plan: Plan, x_m: float, speed_mps: float, accel_mps2: float, decel_mps2: float, dt_s: float
) -> list[tuple[float, float]]:
    """Predicted (x, speed) of the ego at the start of each primitive, then at the plan's end."""
    kin = _Kinematics(accel_mps2, decel_mps2, dt_s)
    states = [(x_m, speed_mps)]
    for primitive in plan.primitives:
        x_m, speed_mps = kin.advance(x_m, speed_mps, primitive.speed_mps, primitive.hold_s)
        states.append((x_m, speed_mps))
    return states


def _gap_open_time(
    obs: Observation,
    lane: int,
    speed_mps: float,
    others: Sequence[PredictedBody],
    kin: _Kinematics,
    gap_params: GapParams,
) -> float | None:
    """Time until the gap check into `lane` passes while the ego drives toward `speed_mps`, neighbours at constant
    speed in their lanes; None if not within MAX_GAP_OPEN_S."""
    x_m, v_mps = obs.x_m, obs.speed_mps
    for k in range(_steps(MAX_GAP_OPEN_S, kin.dt_s) + 1):
        t_s = k * kin.dt_s
        moved = [PredictedBody(o.vehicle_id, o.x_m + o.speed_mps * t_s, o.speed_mps, o.length_m) for o in others]
        if gap_check_states(lane, x_m, v_mps, moved, gap_params).ok:
            return t_s
        x_m, v_mps = kin.step(x_m, v_mps, speed_mps)
    return None


def _opening_phase(
    obs: Observation,
    lane: int,
    road: RoadSpec,
    cruise_mps: float,
    limit_mps: float,
    kin: _Kinematics,
    gap_params: GapParams,
) -> tuple[float, float] | None:
    """(speed, hold) of a phase in the current lane that opens a gap into `lane`, or None if none is needed/found.

    Tries speeding up (to pass a neighbour beside or behind) and slowing down (to drop behind one ahead) by
    SPEED_ADJUST_MPS and keeps whichever opens the gap sooner; the first tried wins a tie.
    """
    others = [
        PredictedBody(b.vehicle_id, b.x_m, b.speed_mps, b.length_m)
        for b in vehicles_in_lanes(obs.neighbours, (lane,), road)
    ]
    if gap_check_states(lane, obs.x_m, obs.speed_mps, others, gap_params).ok:
        return None
    faster = min(limit_mps, cruise_mps + SPEED_ADJUST_MPS)
    slower = max(0.0, cruise_mps - SPEED_ADJUST_MPS)
    # Whoever is closest decides which way is natural: a neighbour level or behind is passed, one ahead let go.
    nearest = min(others, key=lambda o: (abs(o.x_m - obs.x_m), o.vehicle_id))
    candidates = [faster, slower] if nearest.x_m <= obs.x_m else [slower, faster]
    best: tuple[float, float] | None = None
    for speed in candidates:
        if abs(speed - cruise_mps) < 0.5:  # already at the limit (or standing): this way cannot open anything
            continue
        t_s = _gap_open_time(obs, lane, speed, others, kin, gap_params)
        if t_s is not None and (best is None or t_s < best[1] - _EPS):
            best = (speed, t_s)
    if best is None:
        return None
    speed, t_s = best
    accel = kin.accel_mps2 if speed > obs.speed_mps else kin.decel_mps2
    hold_s = max(t_s, MIN_GAP_OPEN_S, abs(speed - obs.speed_mps) / accel)
    return speed, _on_grid(hold_s, kin.dt_s)


def gap_seeking_speed(
    goal: Goal, obs: Observation, road: RoadSpec, constraints: Constraints, cruise_mps: float, dt_s: float = 0.1,
) -> float | None:
    """The speed that opens a gap into the next lane toward `goal` (faster or slower than cruise), else None.

    None when the goal needs no lane change, the next lane has a gap already by the local check, or neither
    way opens one. Used by a NACKed vehicle while it waits to ask again (docs/vehicle.md).
    """
    target = goal_lane(goal, road)
    if target is None or obs.lane == target:
        return None
    highway_target = road.lanes_count if isinstance(goal, TakeExitGoal) else target
    path = _lane_path(obs.lane, highway_target) if obs.lane != highway_target else [target]
    limit_mps = min(road.speed_limit_mps, constraints.max_speed_mps)
    kin = _Kinematics(min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_accel_mps2),
                      min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_decel_mps2), dt_s)
    opening = _opening_phase(obs, path[0], road, cruise_mps, limit_mps, kin, DEFAULT_GAP)
    return None if opening is None else opening[0]


def drivable(plan: Plan, speed_mps: float, constraints: Constraints, dt_s: float = 0.1) -> Plan:
    """`plan` with every primitive's speed brought within reach of the one before (the first: of `speed_mps`).

    The arbiter refuses a primitive whose speed differs from the previous one by more than the intent's
    acceleration (or deceleration) times its hold; a plan proposed at cruise speed by a vehicle that has just
    been slowed down (or stopped) would be refused for ever. Speeds are clamped toward the previous one by that
    bound less a margin, so the vehicle asks for a ramp instead. The margin is what the speed can change in one
    step at the world's bound: the arbiter checks from the requester's latest BSM, a step after the observation.
    A plan that is drivable already is returned as it is (the same object).
    """
    margin_mps = PLANNER_ACCEL_LIMIT_MPS2 * dt_s
    accel = min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_accel_mps2)
    decel = min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_decel_mps2)
    previous = max(0.0, speed_mps)
    out: list[PlanPrimitive] = []
    changed = False
    for primitive in plan.primitives:
        lo = previous - max(0.0, decel * primitive.hold_s - margin_mps)
        hi = previous + max(0.0, accel * primitive.hold_s - margin_mps)
        speed = primitive.speed_mps
        if speed > hi + _EPS or speed < lo - _EPS:
            speed = round(min(max(speed, lo), hi), 4)
            changed = True
        out.append(PlanPrimitive(target_lane=primitive.target_lane, speed_mps=max(0.0, speed), hold_s=primitive.hold_s))
        previous = out[-1].speed_mps
    return Plan(primitives=tuple(out)) if changed else plan


def _lane_path(from_lane: int, to_lane: int) -> list[int]:
    step = 1 if to_lane > from_lane else -1
    return list(range(from_lane + step, to_lane + step, step))


def _maneuver(goal: Goal, from_lane: int, to_lane: int) -> Maneuver:
    if isinstance(goal, TakeExitGoal):
        return "take_exit"
    if abs(to_lane - from_lane) > 1:
        return "multi_lane_change"
    return "lane_change_right" if to_lane > from_lane else "lane_change_left"


def propose(
    goal: Goal,
    obs: Observation,
    road: RoadSpec,
    constraints: Constraints = DEFAULT_CONSTRAINTS,
    priority_class: PriorityClass = "normal",
    *,
    cruise_speed_mps: float | None = None,
    dt_s: float = 0.1,
    open_gap: bool = False,
    gap_params: GapParams = DEFAULT_GAP,
) -> tuple[Intent, Plan] | None:
    """An intent and plan that take the ego from its lane to its goal, or None if there is nothing to propose.

    None when the goal already holds, for keep_lane, and when the goal cannot be planned (an exit already
    passed, a goal lane off the road). Otherwise the plan is:

    1. only with `open_gap=True`: a gap-opening phase in the current lane, when the gap check into the next
       lane fails now (e.g. a neighbour alongside): drive SPEED_ADJUST_MPS faster or slower until it would pass.
       MIND-CAVs proposes *direct* plans (the default): resolving conflicts with other vehicles is the edge's
       job (paper §V-B), so the proposal states what the vehicle wants, not a locally negotiated compromise;
    2. one primitive per lane toward the goal (target = next lane, hold = LANE_CHANGE_S);
    3. for take_exit: the rightmost lane is held until the ego is predicted to be beside the exit lane
       (its whole body inside the exit's extent), then a primitive into the exit lane;
    4. a cruise primitive (CRUISE_HOLD_S) in the goal lane.

    Speeds are the cruise speed (`cruise_speed_mps`, default the current speed), within the road's limit and
    `constraints.max_speed_mps`; the horizon is the plan's duration. A take_exit whose deadline (`within_s`,
    counted from sim time 0) would be missed at cruise speed holds at the limit instead.
    """
    target = goal_lane(goal, road)
    if target is None or obs.lane == target or not valid_lane(target, road):
        return None
    limit_mps = min(road.speed_limit_mps, constraints.max_speed_mps)
    cruise_mps = min(limit_mps, max(0.0, obs.speed_mps if cruise_speed_mps is None else cruise_speed_mps))
    accel = min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_accel_mps2)
    decel = min(PLANNER_ACCEL_LIMIT_MPS2, constraints.max_decel_mps2)
    kin = _Kinematics(accel, decel, dt_s)

    exit_goal = isinstance(goal, TakeExitGoal)
    highway_target = road.lanes_count if exit_goal else target
    if exit_goal and obs.lane > road.lanes_count:
        return None  # in some lane beyond the highway that is not the exit: nothing this planner knows
    path = _lane_path(obs.lane, highway_target) if obs.lane != highway_target else []
    first_lane = path[0] if path else target

    primitives: list[PlanPrimitive] = []
    change_mps = cruise_mps
    # Opening a gap only makes sense for a change that starts right away (not for an exit still ahead)
    opening = None
    if open_gap and (path or lane_available(first_lane, obs.x_m, road)):
        opening = _opening_phase(obs, first_lane, road, cruise_mps, limit_mps, kin, gap_params)
    if opening is not None:
        change_mps, hold_s = opening
        primitives.append(PlanPrimitive(target_lane=obs.lane, speed_mps=change_mps, hold_s=hold_s))
    primitives += [PlanPrimitive(target_lane=lane, speed_mps=change_mps, hold_s=LANE_CHANGE_S) for lane in path]

    if exit_goal:
        exit_part = _exit_primitives(goal, obs, road, primitives, cruise_mps, limit_mps, kin)
        if exit_part is None:
            return None
        primitives += exit_part
    else:
        primitives.append(PlanPrimitive(target_lane=target, speed_mps=cruise_mps, hold_s=CRUISE_HOLD_S))

    # At most lanes_count - 1 changes + opening + hold + exit + cruise <= 11 for the 8 lanes RoadSpec allows
    assert len(primitives) <= MAX_PLAN_PRIMITIVES, primitives
    plan = Plan(primitives=tuple(primitives))
    intent = Intent(
        goal=goal,
        maneuver=_maneuver(goal, obs.lane, target),
        horizon_s=round(plan.duration_s, 6),
        constraints=constraints,
        priority_class=priority_class,
    )
    return intent, plan


def _exit_primitives(
    goal: TakeExitGoal,
    obs: Observation,
    road: RoadSpec,
    so_far: list[PlanPrimitive],
    cruise_mps: float,
    limit_mps: float,
    kin: _Kinematics,
) -> list[PlanPrimitive] | None:
    """Hold in the rightmost lane until beside the exit lane, change into it and cruise; None if it is missed."""
    window = exit_entry_window_m(road)
    exit_lane = road.exit_lane
    assert window is not None and exit_lane is not None
    enter_lo_m, enter_hi_m = window
    x_m, v_mps = obs.x_m, obs.speed_mps
    for primitive in so_far:
        x_m, v_mps = kin.advance(x_m, v_mps, primitive.speed_mps, primitive.hold_s)
    elapsed_s = sum(p.hold_s for p in so_far)

    prev_mps = so_far[-1].speed_mps if so_far else obs.speed_mps

    def hold_until_window(speed_mps: float) -> tuple[float, float, float]:
        """(hold, x, v) after driving at `speed_mps` in the rightmost lane until the entry window opens.

        A hold that is needed at all lasts at least as long as its speed change takes, so it stays feasible.
        """
        accel = kin.accel_mps2 if speed_mps > prev_mps else kin.decel_mps2
        min_steps = math.ceil(abs(speed_mps - prev_mps) / accel / kin.dt_s - _EPS)
        x, v, k = x_m, v_mps, 0
        while (x < enter_lo_m or 0 < k < min_steps) and k * kin.dt_s < MAX_HOLD_S:
            x, v = kin.step(x, v, speed_mps)
            k += 1
        return round(k * kin.dt_s, 6), x, v

    hold_mps = cruise_mps
    hold_s, x_enter_m, v_enter = hold_until_window(hold_mps)
    if goal.within_s is not None and obs.sim_time_s + elapsed_s + hold_s + LANE_CHANGE_S > goal.within_s:
        hold_mps = limit_mps  # the deadline is at stake: the limit is the fastest a plan may go
        hold_s, x_enter_m, v_enter = hold_until_window(hold_mps)
    part: list[PlanPrimitive] = []
    if hold_s > PLAN_HOLD_LOOKAHEAD_S:
        # the exit is farther than one plan commits to: wait in the rightmost lane, re-plan later
        return [PlanPrimitive(target_lane=road.lanes_count, speed_mps=hold_mps, hold_s=PLAN_HOLD_LOOKAHEAD_S)]
    if hold_s > 0:
        part.append(PlanPrimitive(target_lane=road.lanes_count, speed_mps=hold_mps, hold_s=hold_s))
    if x_enter_m < enter_lo_m:
        return part or None  # the exit is farther than one plan covers: wait in the rightmost lane, re-plan later
    x_done_m, _ = kin.advance(x_enter_m, v_enter, hold_mps, LANE_CHANGE_S)
    if x_enter_m > enter_hi_m or x_done_m > enter_hi_m:
        return None  # too late for this exit
    part.append(PlanPrimitive(target_lane=exit_lane, speed_mps=hold_mps, hold_s=LANE_CHANGE_S))
    part.append(PlanPrimitive(target_lane=exit_lane, speed_mps=hold_mps, hold_s=CRUISE_HOLD_S))
    return part


__all__ = [
    "CRUISE_HOLD_S",
    "LANE_CHANGE_S",
    "MAX_GAP_OPEN_S",
    "MAX_PLAN_PRIMITIVES",
    "SPEED_ADJUST_MPS",
    "VEHICLE_LENGTH_M",
    "drivable",
    "gap_seeking_speed",
    "goal_lane",
    "goal_satisfied",
    "predict_primitive_starts",
    "propose",
]
