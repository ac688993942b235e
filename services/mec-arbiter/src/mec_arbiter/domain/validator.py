"""Deterministic spatio-temporal validator: plan well-formedness, kinematic feasibility and conflicts (Alg. 1)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from mindcavs_proto import BSM, SCHEMA_VERSION, ActivePlan, IntentRequest, Plan, ValidatorVerdict

from .context import ArbiterLimits, ArbitrationContext, StartState, start_state
from .occupancy import Occupancy, plan_occupancy, state_occupancy, steps
from .traffic import Conflict, Prediction, SafetyRules, Traffic, pack

_EPS = 1e-9
# (first step, last step, s range) -> what `build_traffic` gives for them, for one request and context (joint
# revision passes one that redoes only the yielder's row, see `joint._TrafficAround`)
TrafficOf = Callable[[int, int, tuple[float, float]], Traffic]
MAX_REASONS = 8  # a verdict lists at most this many reasons (a garbage plan can have one per primitive)


def rules_of(limits: ArbiterLimits) -> SafetyRules:
    return SafetyRules(
        d_safe_m=limits.d_safe_m,
        min_headway_s=limits.min_headway_s,
        vehicle_length_m=limits.vehicle_length_m,
        margin_m=limits.position_margin_m,
    )


@dataclass(frozen=True)
class Check:
    """Everything the validator worked out for one plan (the revision search reuses it)."""

    verdict: ValidatorVerdict
    occupancy: Occupancy | None = None


def validate(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    plan: Plan | None = None,
    *,
    traffic: Traffic | None = None,
    revised: bool = False,
) -> ValidatorVerdict:
    """Check `plan` (default: the request's own) for `request`'s vehicle against the context.

    Pure and deterministic. A plan that is not well-formed is refused with every reason found and is
    not checked for conflicts (its occupancy would not mean anything). A well-formed plan is checked
    against every active plan in D and the constant-speed prediction of every other vehicle without one,
    with the rules of `SafetyRules` (same lane |delta s| < d_safe, same-lane headway, Euclidean distance).
    `traffic` may be passed when it was already built for this context (the revision search does).
    `revised` marks a plan the arbiter proposes instead of the vehicle's (it may outlast the horizon by
    `limits.max_revision_extension_s`).
    """
    return check(request, context, limits, plan, traffic=traffic, revised=revised).verdict


def check(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    plan: Plan | None = None,
    *,
    traffic: Traffic | None = None,
    revised: bool = False,
    plan_occupancies: dict[str, Occupancy] | None = None,
) -> Check:
    """`validate`, also returning the plan's occupancy."""
    plan = plan if plan is not None else request.plan
    request_reasons = request_form_reasons(request, context, limits)
    if request_reasons:
        return Check(ValidatorVerdict(ok=False, reasons=tuple(request_reasons[:MAX_REASONS])))
    start = start_state(request, context)
    extension = limits.max_revision_extension_s if revised else 0.0
    reasons = plan_form_reasons(request, plan, start, context, limits, horizon_extension_s=extension)
    if reasons:
        return Check(ValidatorVerdict(ok=False, reasons=tuple(reasons[:MAX_REASONS])))
    own = own_occupancy(plan, start, context, limits)
    exit_problem = exit_reason(own, context)
    if exit_problem:
        return Check(ValidatorVerdict(ok=False, reasons=(exit_problem,)), own)
    if traffic is None:
        reach = reach_m(limits, context, float(own.speed_mps.max()))
        s_range = (float(own.s_m[0]) - reach, float(own.s_m[-1]) + reach)
        traffic = build_traffic(
            context, limits, request.vehicle_id, own.start_step, own.end_step, plan_occupancies, s_range
        )
    verdict = conflict_verdict(own, traffic, limits, start.sim_time_s)
    if verdict.ok:
        tail = committed_tail_conflicts(own, context, limits, request.vehicle_id, plan_occupancies)
        if tail:
            verdict = tail_verdict(tail, start.sim_time_s)
    return Check(verdict, own)


def committed_tail_conflicts(
    own: Occupancy,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    exclude: str,
    plan_occupancies: Mapping[str, Occupancy] | None = None,
) -> list[Conflict]:
    """Conflicts of `own`'s continuation with the plans of D that are still running when `own` ends.

    After its plan the requester goes on at its final speed in its final lanes (what every prediction
    assumes of a vehicle whose plan is over). A plan in D is executed as approved, without car following,
    so it cannot make room for a vehicle whose plan ended in its way: every plan of D that ends later is
    checked against that continuation up to its own end (one window per end step). Vehicles without a plan
    are not: after its plan the requester is governed again, and so are they. Nor is a plan that leads in
    the requester's final lane, in that one lane, all the way: the requester then follows it, and
    following is its governor's job (docs/vehicle.md).
    """
    if plan_occupancies is None:
        plan_occupancies = context.plan_occupancies
    first = own.end_step
    end_of: dict[str, int] = {}
    for active in context.active_plans:
        vehicle_id = active.vehicle_id
        if vehicle_id == exclude:
            continue
        occupancy = plan_occupancies.get(vehicle_id)
        if occupancy is None or len(occupancy) == 0:
            occupancy = active_plan_occupancy(active, context.dt_s, limits, context.road.lane_width_m)
        if occupancy.end_step > first:
            end_of[vehicle_id] = occupancy.end_step
    if not end_of:
        return []
    last = max(end_of.values())
    tail = own.extended_to(last).window(first, last)
    reach = reach_m(limits, context, float(tail.speed_mps.max()))
    near = (first, float(tail.s_m[0]) - reach, float(tail.s_m[-1]) + reach)
    predictions = predict_others(
        context, limits, exclude, last, plan_occupancies, near=near, cached=True, only=set(end_of)
    )
    ending_at: dict[int, list[Prediction]] = {}
    for p in predictions:  # sorted by vehicle id
        if p.source == "plan":
            ending_at.setdefault(end_of[p.vehicle_id], []).append(p)
    rules = rules_of(limits)
    found: list[Conflict] = []
    for end in sorted(ending_at):
        traffic = _not_leading(Traffic(ending_at[end], first, end), tail)
        if len(traffic):
            found.extend(traffic.conflicts(tail, rules))
    return sorted(found, key=lambda c: c.vehicle_id)


def _not_leading(traffic: Traffic, tail: Occupancy) -> Traffic:
    """`traffic` without the rows that lead `tail` in its one lane, in that lane, over the whole window."""
    lane = int(tail.lane_lo[0])
    if len(traffic) == 0 or int(tail.lane_hi[0]) != lane:
        return traffic
    leads = (
        (traffic.valid_from == 0)
        & (traffic.s[:, 0] > float(tail.s_m[0]))
        & (traffic.llo == lane).all(axis=1)
        & (traffic.lhi == lane).all(axis=1)
    )
    return traffic.subset(~leads) if leads.any() else traffic


def tail_verdict(tail: list[Conflict], start_time_s: float) -> ValidatorVerdict:
    """The verdict on a plan whose continuation conflicts with plans of D (`committed_tail_conflicts`)."""
    return ValidatorVerdict(
        ok=False,
        reasons=tuple(f"{c.describe(start_time_s)} after this plan ends" for c in tail[:MAX_REASONS]),
        conflicts_with=tuple(c.vehicle_id for c in tail),
    )


def conflict_verdict(
    own: Occupancy, traffic: Traffic, limits: ArbiterLimits, start_time_s: float, details: bool = True
) -> ValidatorVerdict:
    """OK, or the first conflict with each vehicle that has one (`details=False`: who, not why)."""
    nearby = traffic  # rows that never come within reach are dropped inside the check itself
    if not details:
        ids, _ = nearby.conflicting(own, rules_of(limits))
        return ValidatorVerdict(ok=True) if not ids else ValidatorVerdict(ok=False, conflicts_with=ids)
    conflicts = nearby.conflicts(own, rules_of(limits))
    if not conflicts:
        return ValidatorVerdict(ok=True)
    return ValidatorVerdict(
        ok=False,
        reasons=tuple(c.describe(start_time_s) for c in conflicts[:MAX_REASONS]),
        conflicts_with=tuple(c.vehicle_id for c in conflicts),
    )


# The latest `own_occupancy`: (its inputs, the occupancy). An approved plan goes into D with the occupancy
# of exactly the plan and start state the check just used; this lets the commit reuse it.
_last_own: tuple[tuple, Occupancy] | None = None


def own_occupancy(plan: Plan, start: StartState, context: ArbitrationContext, limits: ArbiterLimits) -> Occupancy:
    """Occupancy of `plan` for the requester, from its start state at the effective step."""
    global _last_own
    dynamics = limits.dynamics(context.road.lane_width_m)
    key = (plan, start.x_m, start.lane, start.speed_mps, start.sim_time_s, context.dt_s, dynamics)
    occupancy = plan_occupancy(plan, *key[1:6], dynamics)
    _last_own = (key, occupancy)
    return occupancy


def active_plan_occupancy(
    active: ActivePlan, dt_s: float, limits: ArbiterLimits, lane_width_m: float = 4.0
) -> Occupancy:
    """Occupancy of a plan in D from the state it was approved to start from."""
    dynamics = limits.dynamics(lane_width_m)
    key = (
        active.plan,
        active.start_x_m,
        active.start_lane,
        active.start_speed_mps,
        active.start_sim_time_s,
        dt_s,
        dynamics,
    )
    last = _last_own
    if last is not None and _same_inputs(last[0], key):
        return last[1]  # the very plan and start the check just computed (occupancies are never mutated)
    return plan_occupancy(active.plan, *key[1:6], dynamics)


def _same_inputs(a: tuple, b: tuple) -> bool:
    # the plan by identity; numbers equal and of the same sign (0.0 == -0.0, but they are not the same input)
    if a[0] is not b[0] or a[6] != b[6]:
        return False
    return all(x == y and math.copysign(1.0, x) == math.copysign(1.0, y) for x, y in zip(a[1:6], b[1:6], strict=True))


PREDICTION_HEADROOM_STEPS = 200  # a cached prediction reaches this much further than asked, for later requests


def predict_others(
    context: ArbitrationContext,
    limits: ArbiterLimits,
    exclude: str,
    until_step: int,
    plan_occupancies: dict[str, Occupancy] | None = None,
    near: tuple[int, float, float] | None = None,
    *,
    cached: bool = False,
    only: set[str] | None = None,
) -> list[Prediction]:
    """Predicted occupancy of every vehicle but `exclude` up to `until_step`, sorted by vehicle id.

    A vehicle with a plan in D follows its latest BSM until the plan starts, then the plan (shifted by
    how far the vehicle is off its plan at the BSM, once the plan runs), then constant speed in its
    final lane. A vehicle without one keeps lane and speed from its latest BSM.
    `plan_occupancies` may hold precomputed plan occupancies by vehicle id (default: the context's cache).
    `near = (from_step, s_lo, s_hi)` keeps only vehicles whose position over [from_step, until_step]
    comes within [s_lo, s_hi] (positions are non-decreasing, so the ends of that span bound it); the
    others are never built, which keeps a decision O(nearby vehicles) rather than O(region).
    `cached`: use (and fill) `context.prediction_cache`; a prediction may then reach past `until_step`
    (the same values up to it: every prediction is the same sample for sample however far it is extended).
    `only`: predict these vehicles and no others.
    """
    if plan_occupancies is None:
        plan_occupancies = context.plan_occupancies
    cache = context.prediction_cache if cached else None
    predictions: list[Prediction] = []
    plans = {p.vehicle_id: p for p in context.active_plans if p.vehicle_id != exclude}
    width = context.road.lane_width_m
    vehicle_ids = set(plans) | {v for v in context.bsms if v != exclude}
    if only is not None:
        vehicle_ids &= only
    if near is not None and len(vehicle_ids) > 16:
        vehicle_ids = _coarse_near(context, vehicle_ids, plans, until_step, near)
    for vehicle_id in sorted(vehicle_ids):
        bsm = context.bsms.get(vehicle_id)
        active = plans.get(vehicle_id)
        given = plan_occupancies.get(vehicle_id)
        entry = cache.get(vehicle_id) if cache is not None else None
        if entry is not None:
            # the very same inputs (identity, not equality: a cheap and certain test), reaching far enough
            same = entry[0] is active and entry[1] is bsm and entry[2] is given and entry[3] is limits
            if not (same and entry[4] >= until_step):
                entry = None
        if active is not None:
            if entry is not None:
                occupancy, drift = entry[5], entry[6]
            else:
                occupancy = given
                if occupancy is None or len(occupancy) == 0:
                    occupancy = active_plan_occupancy(active, context.dt_s, limits, width)
                drift = 0.0
                if bsm is not None:
                    bsm_step = _bsm_step(bsm, context.dt_s)
                    if occupancy.start_step <= bsm_step <= occupancy.end_step:
                        drift = bsm.x_m - float(occupancy.s_m[bsm_step - occupancy.start_step])
            if near is not None and not _plan_near(occupancy, bsm, drift, until_step, near, context.dt_s):
                continue
            if entry is not None:
                predictions.append(entry[8])
                continue
            until = until_step + (PREDICTION_HEADROOM_STEPS if cache is not None else 0)
            predicted = occupancy
            if bsm is not None:
                if _bsm_step(bsm, context.dt_s) < occupancy.start_step:
                    predicted = _from_bsm(bsm, until, context).followed_by(occupancy)
                elif drift:
                    predicted = occupancy.shifted_from(_bsm_step(bsm, context.dt_s), drift)
            predicted = predicted.extended_to(until)
            # packed once per vehicle and tick (cut by every window of the tick); the Prediction kept whole
            # (a frozen dataclass costs ~1 us to build, dozens are listed per call)
            prediction = Prediction(vehicle_id, predicted, "plan", pack(predicted) if cache is not None else None)
            if cache is not None:
                cache[vehicle_id] = (active, bsm, given, limits, until, occupancy, drift, predicted, prediction)
            predictions.append(prediction)
        elif bsm is not None:
            if near is not None:
                t0 = (near[0] - _bsm_step(bsm, context.dt_s)) * context.dt_s
                t1 = (until_step - _bsm_step(bsm, context.dt_s)) * context.dt_s
                if bsm.x_m + bsm.speed_mps * t1 < near[1] or bsm.x_m + bsm.speed_mps * t0 > near[2]:
                    continue
            if entry is not None:
                predictions.append(entry[8])
                continue
            until = until_step + (PREDICTION_HEADROOM_STEPS if cache is not None else 0)
            predicted = _from_bsm(bsm, until, context)
            prediction = Prediction(vehicle_id, predicted, "state", pack(predicted) if cache is not None else None)
            if cache is not None:
                cache[vehicle_id] = (None, bsm, given, limits, until, None, 0.0, predicted, prediction)
            predictions.append(prediction)
    return predictions


def _coarse_near(
    context: ArbitrationContext, vehicle_ids: set[str], plans: dict, until_step: int, near: tuple[int, float, float]
) -> set[str]:
    """A vectorised superset of the vehicles that can come within `near` (exact checks follow).

    From its BSM a vehicle is somewhere in [x + v_lo t, x + v_hi t]: exactly its speed without a plan,
    anywhere between standing and max(its speed, the speed limit) with one (plans are within the limit).
    Vehicles without a BSM are always kept.
    """
    bsms = context.bsms
    with_bsm = [v for v in vehicle_ids if v in bsms]
    if not with_bsm:
        return vehicle_ids
    x, v, t_b = _bsm_arrays(context, with_bsm)
    has_plan = np.fromiter((vid in plans for vid in with_bsm), bool, len(with_bsm))
    keep = _can_come_near(x, v, t_b, has_plan, context, until_step, near)
    kept = {with_bsm[k] for k in np.flatnonzero(keep).tolist()}
    return kept | (vehicle_ids - set(with_bsm))


def _can_come_near(
    x: np.ndarray,
    v: np.ndarray,
    t_b: np.ndarray,
    has_plan: np.ndarray,
    context: ArbitrationContext,
    until_step: int,
    near: tuple[int, float, float],
) -> np.ndarray:
    """Per BSM (position, speed, time; with a plan or not): can it be within `near` (see `_coarse_near`)."""
    v_hi = np.where(has_plan, np.maximum(v, context.road.speed_limit_mps), v)
    v_lo = np.where(has_plan, 0.0, v)
    t0 = np.maximum(0.0, near[0] * context.dt_s - t_b)
    t1 = np.maximum(0.0, until_step * context.dt_s - t_b)
    return (x + v_hi * t1 >= near[1]) & (x + v_lo * t0 <= near[2])


BSM_TABLE_KEY = ("bsm table",)  # prediction-cache key of the tick's BSMs as arrays (vehicle ids are strings)


@dataclass(frozen=True)
class BsmTable:
    """A tick's BSMs as arrays, made once per tick (kept in the prediction cache under `BSM_TABLE_KEY`)."""

    index: dict[str, int]  # vehicle id -> row, rows in the mapping's order
    ids: list[str]
    objs: list[BSM]
    x_m: np.ndarray
    speed_mps: np.ndarray
    time_s: np.ndarray
    _top_speeds: dict[float, float] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def of(cls, bsms: Mapping[str, BSM]) -> BsmTable:
        ids = list(bsms)
        objs = [bsms[i] for i in ids]
        return cls(
            {vid: k for k, vid in enumerate(ids)},
            ids,
            objs,
            np.fromiter((m.x_m for m in objs), float, len(objs)),
            np.fromiter((m.speed_mps for m in objs), float, len(objs)),
            np.fromiter((m.sim_time_s for m in objs), float, len(objs)),
        )

    def top_speed_mps(self, floor_mps: float) -> float:
        """`max([floor_mps, *speeds])`, as Python's max takes it (a NaN speed never wins), cached per floor."""
        top = self._top_speeds.get(floor_mps)
        if top is None:
            top = self._top_speeds[floor_mps] = max([floor_mps, *(m.speed_mps for m in self.objs)])
        return top


def _bsm_arrays(context: ArbitrationContext, vehicle_ids: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, speed and time of the BSMs of `vehicle_ids` (all in `context.bsms`), as arrays in that order.

    Taken from a table of the tick's BSMs kept in the prediction cache (made once per tick instead of
    three attribute passes per call), row by row where the table holds the very same BSM object.
    """
    bsms = context.bsms
    cache = context.prediction_cache
    if cache is not None:
        table = cache.get(BSM_TABLE_KEY)
        if table is None:
            table = cache[BSM_TABLE_KEY] = BsmTable.of(bsms)
        index, objs = table.index, table.objs
        rows = [index.get(vid, -1) for vid in vehicle_ids]
        if all(k >= 0 and objs[k] is bsms[vid] for k, vid in zip(rows, vehicle_ids, strict=True)):
            take = np.asarray(rows, dtype=np.int64)
            return table.x_m[take], table.speed_mps[take], table.time_s[take]
    b = [bsms[vid] for vid in vehicle_ids]
    return (
        np.fromiter((m.x_m for m in b), float, len(b)),
        np.fromiter((m.speed_mps for m in b), float, len(b)),
        np.fromiter((m.sim_time_s for m in b), float, len(b)),
    )


def relevant_vehicles(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    *,
    table: BsmTable | None = None,
    plans: Mapping[str, ActivePlan] | None = None,
    plan_end_steps: Mapping[str, int] | None = None,
) -> set[str]:
    """Every vehicle that any check of this request (its plan or any revision) could find in conflict.

    A superset by construction: the window runs from the ACK effective step to the PLAN effective step
    plus the longest plan a revision may make, the requester may be anywhere between standing and the
    speed limit, other vehicles as in `_coarse_near`. Vehicles outside it cannot influence the decision,
    so the arbiter decides (and records the context) with the relevant ones only.
    `table` (made from exactly `context.bsms`) and `plans` (D by vehicle id, else `context.active_plans`)
    let the arbiter do this region-wide pass in a few array operations per decision: the same set.
    `plan_end_steps` (D's last step per vehicle, default: a bound from each plan) extends the window for
    plans that run on past it: the committed-plan check follows the requester's continuation up to their end.
    """
    own = context.bsms.get(request.vehicle_id)
    x0, t_own = (
        (own.x_m, own.sim_time_s) if own is not None else (request.observation.x_m, request.observation.sim_time_s)
    )
    if plans is None:
        plans = {p.vehicle_id: p for p in context.active_plans}
    if not math.isfinite(x0):
        return set(context.bsms) | set(plans)
    first = context.effective_step
    plan_s = request.plan.duration_s if math.isfinite(request.plan.duration_s) else limits.max_horizon_s
    span_s = min(plan_s, limits.max_horizon_s) + limits.max_revision_extension_s + 3 * limits.lane_change_s + 2.0
    last = max(first, context.revision_effective_step or first) + steps(span_s, context.dt_s)
    v_own = max(context.road.speed_limit_mps, own.speed_mps if own is not None else 0.0)
    if table is None:
        reach = reach_m(limits, context, v_own)
    else:
        reach = reach_at_m(limits, max(v_own, table.top_speed_mps(context.road.speed_limit_mps)))
    t_last = last * context.dt_s - t_own
    near = (first, x0 - reach, x0 + v_own * max(0.0, t_last) + reach)
    if table is None:
        everyone = (set(plans) | set(context.bsms)) - {request.vehicle_id}
        kept = _coarse_near(context, everyone, plans, last, near)
    else:
        kept = _near_in_table(table, plans, context, last, near)
        kept.discard(request.vehicle_id)
    # Plans of D that run on past the window: `committed_tail_conflicts` checks them against the requester's
    # continuation up to their own end, so they are looked at over the longer window (the same test).
    if plan_end_steps is None:
        plan_end_steps = {v: _plan_end_bound(p, context.dt_s, limits) for v, p in plans.items()}
    running_on = {v: end for v, end in plan_end_steps.items() if end > last and v != request.vehicle_id}
    if running_on:
        tail_last = max(running_on.values())
        t_tail = tail_last * context.dt_s - t_own
        near_tail = (first, x0 - reach, x0 + v_own * max(0.0, t_tail) + reach)
        kept |= _coarse_near(context, set(running_on), plans, tail_last, near_tail)
    # plan vehicles without a BSM: kept whatever their plan (their occupancy decides)
    return kept | {request.vehicle_id}


def _plan_end_bound(active: ActivePlan, dt_s: float, limits: ArbiterLimits) -> int:
    """A last step no occupancy of `active` goes past (its duration, plus a full lane change per primitive)."""
    duration_s = active.plan.duration_s + len(active.plan.primitives) * limits.lane_change_s
    if not math.isfinite(duration_s):
        return active.start_step + steps(limits.max_horizon_s + limits.max_revision_extension_s, dt_s)
    return active.start_step + steps(duration_s, dt_s) + 1


def _near_in_table(
    table: BsmTable, plans: Mapping[str, ActivePlan], context: ArbitrationContext, until_step: int, near: tuple
) -> set[str]:
    """`_coarse_near` over every vehicle of the table and of `plans`: the same arithmetic, all rows at once."""
    has_plan = np.zeros(len(table.ids), dtype=bool)
    has_plan[[k for vid in plans if (k := table.index.get(vid)) is not None]] = True
    keep = _can_come_near(table.x_m, table.speed_mps, table.time_s, has_plan, context, until_step, near)
    ids = table.ids
    kept = {ids[k] for k in np.flatnonzero(keep).tolist()}
    return kept | (plans.keys() - table.index.keys())


def _plan_near(
    occ: Occupancy, bsm: BSM | None, drift: float, until_step: int, near: tuple[int, float, float], dt_s: float
) -> bool:
    from_step, s_lo, s_hi = near
    s_m, start_step = occ.s_m, occ.start_step
    end_index = s_m.shape[0] - 1
    if bsm is not None and _bsm_step(bsm, dt_s) < start_step:
        first = min(bsm.x_m, float(s_m[0]))
    else:
        first = float(s_m[min(max(from_step - start_step, 0), end_index)]) + drift  # occ.index_of(from_step)
    last = float(s_m[min(max(until_step - start_step, 0), end_index)]) + drift
    if until_step > start_step + end_index:  # past occ.end_step
        last += float(occ.speed_mps[-1]) * (until_step - occ.end_step) * dt_s
    return last >= s_lo and first <= s_hi


def reach_m(limits: ArbiterLimits, context: ArbitrationContext, own_v_max_mps: float) -> float:
    """Largest centre distance at which any rule can bite (headway at the fastest speed around, margins)."""
    v_max = max([own_v_max_mps, context.road.speed_limit_mps, *(b.speed_mps for b in context.bsms.values())])
    return reach_at_m(limits, v_max)


def reach_at_m(limits: ArbiterLimits, v_max_mps: float) -> float:
    return limits.vehicle_length_m + limits.min_headway_s * v_max_mps + limits.position_margin_m + limits.d_safe_m


def build_traffic(
    context: ArbitrationContext,
    limits: ArbiterLimits,
    exclude: str,
    first_step: int,
    last_step: int,
    plan_occupancies: dict[str, Occupancy] | None = None,
    s_range: tuple[float, float] | None = None,
) -> Traffic:
    """The other vehicles' predictions packed over [first_step, last_step] (only those near `s_range`)."""
    near = (first_step, s_range[0], s_range[1]) if s_range is not None else None
    predictions = predict_others(context, limits, exclude, last_step, plan_occupancies, near=near, cached=True)
    held = side_followers(context, limits, exclude, predictions)
    # a follower's desired speed is at most the limit, and its filter passes a vehicle under a share of it
    return Traffic(predictions, first_step, last_step, held,
                   limits.side_follow_min_share * context.road.speed_limit_mps if held else math.inf)


def side_followers(
    context: ArbitrationContext, limits: ArbiterLimits, requester: str, predictions: list[Prediction]
) -> frozenset[str]:
    """The vehicles predicted to stay behind `requester` (held rows, `SafetyRules`): connected, without a
    plan, one lane over and at least `side_follow_lead_m` behind it in the tick's BSMs.

    Their safety filter keeps them out of the requester's side (a side row, docs/vehicle.md), as a follower
    in the same lane keeps its headway; predicted at constant speed, a requester slowing beside them would
    be refused for a pass that does not happen. Background traffic (IDM/MOBIL) has no such rule.
    """
    own = context.bsms.get(requester)
    if not limits.side_follow or own is None:
        return frozenset()
    held = set()
    for p in predictions:
        b = context.bsms.get(p.vehicle_id) if p.source == "state" else None
        if b is not None and b.connected and abs(b.lane - own.lane) == 1 \
                and b.x_m <= own.x_m - limits.side_follow_lead_m:
            held.add(p.vehicle_id)
    return frozenset(held)


def _bsm_step(bsm: BSM, dt_s: float) -> int:
    return steps(bsm.sim_time_s, dt_s)


def _from_bsm(bsm: BSM, until_step: int, context: ArbitrationContext) -> Occupancy:
    horizon_s = max(0, until_step - _bsm_step(bsm, context.dt_s)) * context.dt_s
    return state_occupancy(bsm, horizon_s, context.dt_s, context.road.lane_width_m, context.road.lanes_count)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def request_form_reasons(request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> list[str]:
    """What is wrong with the request itself (not its plan): run, versions, observation, intent numbers."""
    reasons: list[str] = []
    if request.schema_version != SCHEMA_VERSION:
        reasons.append(f"schema_version {request.schema_version} is not supported (expected {SCHEMA_VERSION})")
    if request.observation.schema_version != SCHEMA_VERSION:
        reasons.append(f"observation schema_version {request.observation.schema_version} is not supported")
    if request.run_id != context.run_id:
        reasons.append(f"request is for run {request.run_id!r}, the current run is {context.run_id!r}")
    obs = request.observation
    if obs.vehicle_id != request.vehicle_id:
        reasons.append(f"observation is of vehicle {obs.vehicle_id!r}, the request of {request.vehicle_id!r}")
    if not _finite(obs.x_m, obs.y_m, obs.speed_mps, obs.heading_rad, obs.sim_time_s, request.sim_time_s):
        reasons.append("observation has a non-finite number (NaN or infinity)")
    elif obs.speed_mps < 0:
        reasons.append(f"observation speed {obs.speed_mps:.2f} m/s is negative")
    intent = request.intent
    c = intent.constraints
    if not _finite(intent.horizon_s, c.min_gap_m, c.max_accel_mps2, c.max_decel_mps2, c.max_speed_mps):
        reasons.append("intent has a non-finite number (NaN or infinity)")
    elif intent.horizon_s > limits.max_horizon_s + _EPS:
        reasons.append(f"horizon {intent.horizon_s:.1f} s exceeds the maximum {limits.max_horizon_s:.1f} s")
    if obs.lane not in context.valid_lanes:
        reasons.append(
            f"observed lane {obs.lane} is outside {context.valid_lanes.start}..{context.valid_lanes.stop - 1}"
        )
    return reasons


def plan_form_reasons(
    request: IntentRequest,
    plan: Plan,
    start: StartState,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    horizon_extension_s: float = 0.0,
) -> list[str]:
    """Well-formedness and kinematic feasibility of `plan` from `start` (empty: fine).

    A revised plan may last up to `horizon_extension_s` longer than the intent's horizon (a delay
    makes it longer); the vehicle's own plan may not.
    """
    reasons: list[str] = []
    if len(plan.primitives) > limits.max_primitives:
        reasons.append(f"plan has {len(plan.primitives)} primitives, more than the maximum {limits.max_primitives}")
        return reasons
    if not _finite(start.x_m, start.speed_mps):
        reasons.append("the vehicle's state has a non-finite number (NaN or infinity)")
        return reasons
    for i, p in enumerate(plan.primitives, start=1):
        if not _finite(p.speed_mps, p.hold_s):
            reasons.append(f"primitive {i}: non-finite speed or hold (NaN or infinity)")
        elif p.hold_s <= 0:
            reasons.append(f"primitive {i}: hold {p.hold_s} s is not positive")
        elif p.speed_mps < 0:
            reasons.append(f"primitive {i}: speed {p.speed_mps} m/s is negative")
    if reasons:
        return reasons

    intent = request.intent
    constraints = intent.constraints
    duration_s = plan.duration_s
    if duration_s > intent.horizon_s + horizon_extension_s + context.dt_s + _EPS:
        extra = f" + {horizon_extension_s:.1f} s allowed for a revision" if horizon_extension_s else ""
        reasons.append(
            f"plan lasts {duration_s:.1f} s, longer than the intent's horizon {intent.horizon_s:.1f} s{extra}"
        )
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


def plan_form_ok(
    request: IntentRequest,
    primitives: tuple,
    start: StartState,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    horizon_extension_s: float = 0.0,
) -> bool:
    """`not plan_form_reasons(...)` for a plan given as its primitives, without writing the reasons.

    The revision search checks dozens of candidates per request and only needs whether one is fine.
    """
    if len(primitives) > limits.max_primitives or not _finite(start.x_m, start.speed_mps):
        return False
    isfinite = math.isfinite
    for p in primitives:
        if not (isfinite(p.speed_mps) and isfinite(p.hold_s)) or p.hold_s <= 0 or p.speed_mps < 0:
            return False
    intent = request.intent
    constraints = intent.constraints
    duration_s = sum(p.hold_s for p in primitives)
    if duration_s > intent.horizon_s + horizon_extension_s + context.dt_s + _EPS:
        return False
    if duration_s > limits.max_horizon_s + _EPS:
        return False
    lanes = context.valid_lanes
    speed_cap_mps = min(context.road.speed_limit_mps, constraints.max_speed_mps) + _EPS
    accel_mps2 = min(limits.accel_limit_mps2, constraints.max_accel_mps2)
    decel_mps2 = min(limits.accel_limit_mps2, constraints.max_decel_mps2)
    tol = limits.speed_tolerance_mps
    lane, speed = start.lane, start.speed_mps
    for p in primitives:
        if p.target_lane not in lanes or abs(p.target_lane - lane) > 1:
            return False
        if p.speed_mps > speed_cap_mps:
            return False
        delta_mps = p.speed_mps - speed
        if abs(delta_mps) > (accel_mps2 if delta_mps > 0 else decel_mps2) * p.hold_s + tol:
            return False
        lane, speed = p.target_lane, p.speed_mps
    return True


def exit_reason(own: Occupancy, context: ArbitrationContext) -> str | None:
    # The exit lane exists only along [start_x, start_x + length]: a change into it must happen there.
    exit_spec, exit_lane = context.road.exit, context.road.exit_lane
    if exit_spec is None or exit_lane is None:
        return None
    end_x_m = exit_spec.start_x_m + exit_spec.length_m
    entering = (own.lane_hi == exit_lane) & (own.lane_lo < exit_lane)
    outside = entering & ((own.s_m < exit_spec.start_x_m) | (own.s_m > end_x_m))
    if outside.any():
        i = int(np.argmax(outside))
        return (
            f"lane change into exit lane {exit_lane} at x={own.s_m[i]:.1f} m, "
            f"but the exit lane only exists for x in [{exit_spec.start_x_m:.1f}, {end_x_m:.1f}] m"
        )
    return None
