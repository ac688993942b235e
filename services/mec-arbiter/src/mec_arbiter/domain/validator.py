"""Deterministic spatio-temporal validator: plan well-formedness, kinematic feasibility and conflicts (Alg. 1)."""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import BSM, ActivePlan, IntentRequest, Plan, ValidatorVerdict

from .context import ArbiterLimits, ArbitrationContext, StartState, start_state
from .occupancy import Occupancy, first_conflict, plan_occupancy, state_occupancy

_EPS = 1e-9


@dataclass(frozen=True)
class Prediction:
    """Predicted occupancy of another vehicle and where it came from ("plan" in D, or "state")."""

    vehicle_id: str
    occupancy: Occupancy
    source: str


def validate(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    plan: Plan | None = None,
) -> ValidatorVerdict:
    """Check `plan` (default: the request's own) for `request`'s vehicle against the context.

    Pure and deterministic. A plan that is not well-formed is refused with every reason found and is
    not checked for conflicts (its occupancy would not mean anything). A well-formed plan conflicts
    with another vehicle when, at some common step, they share a lane and |delta s| < d_safe; every
    active plan in D and the constant-speed prediction of every other vehicle without one are checked.
    """
    plan = plan if plan is not None else request.plan
    start = start_state(request, context)
    reasons = _form_reasons(request, plan, start, context, limits)
    if reasons:
        return ValidatorVerdict(ok=False, reasons=tuple(reasons))

    own = plan_occupancy(
        plan,
        start.x_m,
        start.lane,
        start.speed_mps,
        start.sim_time_s,
        context.dt_s,
        limits.accel_limit_mps2,
        lane_change_s=limits.lane_change_s,
    )
    exit_reason = _exit_reason(own, context)
    if exit_reason:
        return ValidatorVerdict(ok=False, reasons=(exit_reason,))

    conflict_reasons: list[str] = []
    conflicts_with: list[str] = []
    for other in predict_others(context, limits, exclude=request.vehicle_id, until_step=own.end_step):
        hit = first_conflict(own, other.occupancy, limits.d_safe_m)
        if hit is None:
            continue
        what = "the approved plan of " if other.source == "plan" else ""
        conflict_reasons.append(
            f"conflict with {what}{other.vehicle_id} in lane {hit.lane} at t=+{hit.t_s - start.sim_time_s:.1f} s "
            f"(gap {hit.gap_m:.1f} m < {limits.d_safe_m:.1f} m)"
        )
        conflicts_with.append(other.vehicle_id)
    if conflict_reasons:
        return ValidatorVerdict(ok=False, reasons=tuple(conflict_reasons), conflicts_with=tuple(conflicts_with))
    return ValidatorVerdict(ok=True)


def active_plan_occupancy(active: ActivePlan, dt_s: float, limits: ArbiterLimits) -> Occupancy:
    """Occupancy of a plan in D from the state it was approved to start from."""
    return plan_occupancy(
        active.plan,
        active.start_x_m,
        active.start_lane,
        active.start_speed_mps,
        active.start_sim_time_s,
        dt_s,
        limits.accel_limit_mps2,
        lane_change_s=limits.lane_change_s,
    )


def predict_others(
    context: ArbitrationContext, limits: ArbiterLimits, exclude: str, until_step: int
) -> list[Prediction]:
    """Predicted occupancy of every vehicle but `exclude` up to `until_step`, sorted by vehicle id.

    A vehicle with a plan in D follows its latest BSM until the plan starts, then the plan, then
    constant speed in its final lane. A vehicle without one keeps lane and speed from its latest BSM.
    """
    predictions: list[Prediction] = []
    plans = {p.vehicle_id: p for p in context.active_plans if p.vehicle_id != exclude}
    for vehicle_id in sorted(set(plans) | {v for v in context.bsms if v != exclude}):
        bsm = context.bsms.get(vehicle_id)
        active = plans.get(vehicle_id)
        if active is not None:
            occupancy = active_plan_occupancy(active, context.dt_s, limits)
            if bsm is not None and _bsm_step(bsm, context.dt_s) < occupancy.start_step:
                occupancy = _from_bsm(bsm, until_step, context.dt_s).followed_by(occupancy)
            predictions.append(Prediction(vehicle_id, occupancy.extended_to(until_step), "plan"))
        elif bsm is not None:
            predictions.append(Prediction(vehicle_id, _from_bsm(bsm, until_step, context.dt_s), "state"))
    return predictions


def _bsm_step(bsm: BSM, dt_s: float) -> int:
    return int(round(bsm.sim_time_s / dt_s + _EPS))


def _from_bsm(bsm: BSM, until_step: int, dt_s: float) -> Occupancy:
    horizon_s = max(0, until_step - _bsm_step(bsm, dt_s)) * dt_s
    return state_occupancy(bsm, horizon_s, dt_s)


def _form_reasons(
    request: IntentRequest, plan: Plan, start: StartState, context: ArbitrationContext, limits: ArbiterLimits
) -> list[str]:
    reasons: list[str] = []
    if request.run_id != context.run_id:
        reasons.append(f"request is for run {request.run_id!r}, the current run is {context.run_id!r}")
    if request.observation.vehicle_id != request.vehicle_id:
        reasons.append(
            f"observation is of vehicle {request.observation.vehicle_id!r}, the request of {request.vehicle_id!r}"
        )

    intent = request.intent
    constraints = intent.constraints
    if intent.horizon_s > limits.max_horizon_s + _EPS:
        reasons.append(f"horizon {intent.horizon_s:.1f} s exceeds the maximum {limits.max_horizon_s:.1f} s")
    duration_s = plan.duration_s
    if duration_s > intent.horizon_s + context.dt_s + _EPS:
        reasons.append(f"plan lasts {duration_s:.1f} s, longer than the intent's horizon {intent.horizon_s:.1f} s")
    if duration_s > limits.max_horizon_s + _EPS:
        reasons.append(f"plan lasts {duration_s:.1f} s, longer than the maximum {limits.max_horizon_s:.1f} s")

    lanes = context.valid_lanes
    speed_limit_mps = context.road.speed_limit_mps
    accel_mps2 = min(limits.accel_limit_mps2, constraints.max_accel_mps2)
    decel_mps2 = min(limits.accel_limit_mps2, constraints.max_decel_mps2)
    tol = limits.speed_tolerance_mps
    lane, speed = start.lane, start.speed_mps
    for i, primitive in enumerate(plan.primitives, start=1):
        where = f"primitive {i}"
        if primitive.target_lane not in lanes:
            reasons.append(f"{where}: lane {primitive.target_lane} is outside {lanes.start}..{lanes.stop - 1}")
        elif abs(primitive.target_lane - lane) > 1:
            reasons.append(f"{where}: lane {lane} -> {primitive.target_lane} changes more than one lane at once")
        if primitive.speed_mps > speed_limit_mps + _EPS:
            reasons.append(
                f"{where}: speed {primitive.speed_mps:.2f} m/s exceeds the speed limit {speed_limit_mps:.2f} m/s"
            )
        if primitive.speed_mps > constraints.max_speed_mps + _EPS:
            reasons.append(
                f"{where}: speed {primitive.speed_mps:.2f} m/s exceeds the intent's own "
                f"max_speed_mps {constraints.max_speed_mps:.2f}"
            )
        delta_mps = primitive.speed_mps - speed
        bound_mps2 = accel_mps2 if delta_mps > 0 else decel_mps2
        if abs(delta_mps) > bound_mps2 * primitive.hold_s + tol:
            verb = "accelerate" if delta_mps > 0 else "decelerate"
            reasons.append(
                f"{where}: cannot {verb} from {speed:.2f} to {primitive.speed_mps:.2f} m/s in {primitive.hold_s:.1f} s "
                f"(needs {abs(delta_mps) / primitive.hold_s:.2f} m/s^2 > {bound_mps2:.2f} m/s^2)"
            )
        lane, speed = primitive.target_lane, primitive.speed_mps
    return reasons


def _exit_reason(own: Occupancy, context: ArbitrationContext) -> str | None:
    # The exit lane exists only along [start_x, start_x + length]: a change into it must happen there.
    exit_spec, exit_lane = context.road.exit, context.road.exit_lane
    if exit_spec is None or exit_lane is None:
        return None
    end_x_m = exit_spec.start_x_m + exit_spec.length_m
    for i in range(len(own)):
        entering = own.lane_hi[i] == exit_lane and own.lane_lo[i] < exit_lane
        if entering and not exit_spec.start_x_m <= own.s_m[i] <= end_x_m:
            return (
                f"lane change into exit lane {exit_lane} at x={own.s_m[i]:.1f} m, "
                f"but the exit lane only exists for x in [{exit_spec.start_x_m:.1f}, {end_x_m:.1f}] m"
            )
    return None
