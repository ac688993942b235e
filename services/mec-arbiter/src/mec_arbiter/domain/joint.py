"""Joint revision: when a request's own revisions all conflict, ask one blocking vehicle to yield (pure)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from types import MappingProxyType

import numpy as np
from mindcavs_proto import (
    ActivePlan,
    Constraints,
    Directive,
    Intent,
    IntentRequest,
    KeepLaneGoal,
    Observation,
    Plan,
    PlanPrimitive,
    SceneGrid,
    ValidatorVerdict,
)

from .arbitration import Arbitration, arbitrate
from .context import ArbiterLimits, ArbitrationContext, active_plan_from, start_state
from .occupancy import Occupancy
from .reasoner import Reasoner
from .revision import RevisionMemo, UtilityWeights, candidate_conflicts, changes_lanes, finalize, goal_lane, revise
from .traffic import Traffic
from .validator import (
    TrafficOf,
    active_plan_occupancy,
    build_traffic,
    check,
    committed_tail_conflicts,
    exit_reason,
    own_occupancy,
    plan_form_reasons,
    predict_others,
    reach_m,
    request_form_reasons,
    rules_of,
    validate,
)

_EPS = 1e-9
DIRECTIVE_MARK = ":yield:"  # a directive id is <causing request id>:yield:<yielder id>


@dataclass(frozen=True)
class JointPolicy:
    """The cost and fairness bounds of asking a vehicle to yield (docs/arbitration.md, joint revision).

    A yield keeps the vehicle's lane (cancelling a lane change it has not started), lowers its speed by
    one of `speed_drops_mps` in steps of `ramp_step_mps` every `ramp_step_s` (about 1 m/s^2), holds the
    lower speed for one of `slow_holds_s`, then returns to the speed it had for `recover_s`. A candidate
    whose modelled deceleration ever exceeds `max_decel_mps2` is not asked. A vehicle is asked at most
    `budget` times per `budget_window_s` of sim time.
    """

    enabled: bool = True
    speed_drops_mps: tuple[float, ...] = (1.0, 2.0, 3.0)
    slow_holds_s: tuple[float, ...] = (2.0, 4.0)
    ramp_step_mps: float = 0.5
    ramp_step_s: float = 0.5
    recover_s: float = 2.0
    max_decel_mps2: float = 2.0
    budget: int = 2
    budget_window_s: float = 60.0
    score_window_s: float = 10.0  # the common window over which mean speeds are compared

    def as_dict(self) -> dict[str, float | int]:
        """What `ReplayContext.joint` holds (tuples as comma-free indexed keys: the record's dict is flat)."""
        out: dict[str, float | int] = {}
        for name, value in asdict(self).items():
            if name == "enabled":
                continue
            if isinstance(value, tuple):
                for i, v in enumerate(value):
                    out[f"{name}.{i}"] = v
            else:
                out[name] = value
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, float | int]) -> JointPolicy:
        kwargs: dict[str, object] = {}
        for f in fields(cls):
            if f.name == "enabled":
                continue
            if isinstance(getattr(cls, f.name, None), tuple):
                items = sorted((int(k.split(".")[1]), v) for k, v in values.items() if k.startswith(f.name + "."))
                kwargs[f.name] = tuple(float(v) for _, v in items)
            elif f.name in values:
                kwargs[f.name] = type(getattr(JointPolicy(), f.name))(values[f.name])
        return cls(**kwargs)  # type: ignore[arg-type]


@dataclass(frozen=True)
class JointRevision:
    """A joint candidate that passed: the requester's plan, the yielder's directive and the score."""

    plan: Plan
    plan_label: str
    yielder_id: str
    yield_plan: Plan
    yield_label: str
    yield_active: ActivePlan
    yield_occupancy: Occupancy
    requester_mean_speed_mps: float
    yielder_loss_mps: float
    tried: int
    alone_reason: str = ""  # why the requester alone was refused (the first reason of its own verdict)

    @property
    def score(self) -> float:
        return self.requester_mean_speed_mps - self.yielder_loss_mps


def directive_id(request_id: str, yielder_id: str) -> str:
    return f"{request_id}{DIRECTIVE_MARK}{yielder_id}"


def is_directive_id(request_id: str) -> bool:
    return DIRECTIVE_MARK in request_id


def yield_plans(lane: int, speed_mps: float, policy: JointPolicy) -> list[tuple[str, Plan]]:
    """The yield candidates of a vehicle in `lane` at `speed_mps`, least costly first (fixed order)."""
    out: list[tuple[str, Plan]] = []
    for drop in policy.speed_drops_mps:
        low = max(0.0, speed_mps - drop)
        if speed_mps - low < _EPS:
            continue
        for hold in policy.slow_holds_s:
            prims: list[PlanPrimitive] = []
            n = int(np.ceil((speed_mps - low) / policy.ramp_step_mps - _EPS))
            for i in range(1, n):
                prims.append(
                    PlanPrimitive(
                        target_lane=lane,
                        speed_mps=round(speed_mps - i * policy.ramp_step_mps, 6),
                        hold_s=policy.ramp_step_s,
                    )
                )
            prims.append(PlanPrimitive(target_lane=lane, speed_mps=round(low, 6), hold_s=hold + policy.ramp_step_s))
            prims.append(PlanPrimitive(target_lane=lane, speed_mps=round(speed_mps, 6), hold_s=policy.recover_s))
            label = (
                f"slow by {speed_mps - low:.1f} m/s for {hold:.1f} s in lane {lane}, then back to {speed_mps:.1f} m/s"
            )
            out.append((label, Plan(primitives=tuple(prims))))
    return out


def _yield_request(request: IntentRequest, context: ArbitrationContext, yielder_id: str, plan: Plan) -> IntentRequest:
    """The request the yielder would have sent for its yield plan (what the validator checks it as)."""
    bsm = context.bsms[yielder_id]
    limit = max(context.road.speed_limit_mps, bsm.speed_mps, 0.1)
    return IntentRequest(
        request_id=directive_id(request.request_id, yielder_id),
        run_id=request.run_id,
        vehicle_id=yielder_id,
        step=request.step,
        sim_time_s=request.sim_time_s,
        intent=Intent(
            goal=KeepLaneGoal(),
            maneuver="yield",
            horizon_s=plan.duration_s,
            constraints=Constraints(max_speed_mps=limit),
        ),
        plan=plan,
        observation=Observation(
            vehicle_id=yielder_id,
            step=bsm.step,
            sim_time_s=bsm.sim_time_s,
            x_m=bsm.x_m,
            y_m=bsm.y_m,
            heading_rad=bsm.heading_rad,
            speed_mps=bsm.speed_mps,
            lane=bsm.lane,
            scene=SceneGrid(cell_length_m=1.0, behind_m=0.0, ahead_m=0.0, rows=()),
        ),
    )


def _with_plan(
    context: ArbitrationContext, active: ActivePlan, occupancy: Occupancy, without: str | None = None
) -> ArbitrationContext:
    """`context` with `active` as its vehicle's plan (replacing any), without `without`'s plan.

    The prediction cache stays shared: its entries are used only for the very same plan objects, so the
    hypothetical plans here are predicted afresh and everyone else's predictions are reused.
    """
    drop = {active.vehicle_id, without}
    plans = sorted([p for p in context.active_plans if p.vehicle_id not in drop] + [active], key=lambda p: p.vehicle_id)
    occupancies = {v: o for v, o in context.plan_occupancies.items() if v not in drop}
    occupancies[active.vehicle_id] = occupancy
    return replace(context, active_plans=tuple(plans), plan_occupancies=MappingProxyType(occupancies))


class _TrafficAround:
    """The other vehicles' traffic of `rc` for one request, built once per window; for a context that differs
    from `rc` only in one vehicle's plan (a yield), only that vehicle's row is predicted again.

    `for_change` gives the `TrafficOf` the validator and `revise` take: the same traffic `build_traffic` makes
    from the changed context (another vehicle's prediction depends on its own BSM, plan and occupancy alone,
    which the change keeps, and the changed vehicle passes the same near test on its own).
    """

    def __init__(self, rc: ArbitrationContext, limits: ArbiterLimits, exclude: str) -> None:
        self.rc, self.limits, self.exclude = rc, limits, exclude
        self._base: dict[tuple[int, int, tuple[float, float]], Traffic] = {}

    def base(self, first_step: int, last_step: int, s_range: tuple[float, float]) -> Traffic:
        key = (first_step, last_step, s_range)
        traffic = self._base.get(key)
        if traffic is None:
            traffic = self._base[key] = build_traffic(
                self.rc, self.limits, self.exclude, first_step, last_step, s_range=s_range
            )
        return traffic

    def for_change(self, context: ArbitrationContext, vehicle_id: str) -> TrafficOf:
        """Traffic builder for `context`: `rc` with `vehicle_id`'s plan replaced."""

        def traffic_of(first_step: int, last_step: int, s_range: tuple[float, float]) -> Traffic:
            mine = predict_others(context, self.limits, self.exclude, last_step, near=(first_step, *s_range),
                                  cached=True, only={vehicle_id})
            return self.base(first_step, last_step, s_range).with_row(vehicle_id, mine[0] if mine else None)

        return traffic_of


def _own_plan_occupancy(request: IntentRequest, rc: ArbitrationContext, limits: ArbiterLimits) -> Occupancy | None:
    """The occupancy `check` makes of the request's own plan in `rc`; None where `check` refuses the plan
    whatever the other vehicles do (the request or plan not well-formed, or entering the exit outside it).

    A yield changes none of that: only the traffic and tail parts of the check are redone per yield."""
    if request_form_reasons(request, rc, limits):
        return None
    start = start_state(request, rc)
    if plan_form_reasons(request, request.plan, start, rc, limits):
        return None
    own = own_occupancy(request.plan, start, rc, limits)
    return None if exit_reason(own, rc) else own


def _own_plan_passes(
    request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits, own: Occupancy, traffic_of: TrafficOf
) -> bool:
    """`check(request, context, limits).verdict.ok` for an own plan of occupancy `own` (`_own_plan_occupancy`):
    whom it conflicts with, without describing how (the verdict's reasons are not needed here)."""
    reach = reach_m(limits, context, float(own.speed_mps.max()))
    traffic = traffic_of(own.start_step, own.end_step, (float(own.s_m[0]) - reach, float(own.s_m[-1]) + reach))
    if traffic.conflicting(own, rules_of(limits))[0]:
        return False
    return not committed_tail_conflicts(own, context, limits, request.vehicle_id)


def _mean_speed(occupancy: Occupancy, first: int, last: int) -> float:
    occ = occupancy.extended_to(last)
    i = max(0, first - occ.start_step)
    j = last - occ.start_step
    span_s = max(occ.dt_s, (j - i) * occ.dt_s)
    return float(occ.s_m[j] - occ.s_m[i]) / span_s


def _own_conflicts(request: IntentRequest, rc: ArbitrationContext, limits: ArbiterLimits) -> frozenset[str] | None:
    """Whom the requester's own plan conflicts with in `rc` (the validator's traffic check; None: it fails anyway).

    None when the plan fails whatever the others do (not well-formed, or it enters the exit outside it).
    Empty when it passes the traffic check (it may still fail on a committed plan's tail).
    """
    own = check(request, rc, limits, plan=request.plan)
    if own.verdict.ok:
        return frozenset()
    if own.occupancy is None or exit_reason(own.occupancy, rc):
        return None
    occ = own.occupancy
    reach = reach_m(limits, rc, float(occ.speed_mps.max()))
    s_range = (float(occ.s_m[0]) - reach, float(occ.s_m[-1]) + reach)
    traffic = build_traffic(rc, limits, request.vehicle_id, occ.start_step, occ.end_step, None, s_range)
    return frozenset(traffic.conflicting(occ, rules_of(limits))[0])


def _helpless(
    request: IntentRequest, rc: ArbitrationContext, limits: ArbiterLimits, memo: RevisionMemo, blockers: set[str]
) -> frozenset[str]:
    """Blockers whose yield cannot let any plan of the requester pass (their yields would all be refused).

    With one vehicle B's plan replaced by a yield, the requester's own plan and each candidate revision
    still conflict with every vehicle other than B they conflict with in `rc` (those vehicles' predictions
    do not change). So B can only help if the own plan or some candidate conflicts with nobody but B.
    That holds for the blind candidates only: gap-aligned ones are read off the traffic, which B's yield
    changes, so for a request that changes lanes no blocker is ever proven helpless.
    """
    if changes_lanes(request, start_state(request, rc)):
        return frozenset()
    own = _own_conflicts(request, rc, limits)
    if own is not None and not own:
        return frozenset()
    sets = candidate_conflicts(request, rc, limits, memo)
    if any(not ids for ids in sets):
        return frozenset()
    saved = {next(iter(ids)) for ids in sets if len(ids) == 1}
    if own is not None and len(own) == 1:
        saved |= own
    return frozenset(b for b in blockers if b not in saved)


def joint_search(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    blockers: tuple[str, ...],
    not_yielding: frozenset[str],
    policy: JointPolicy,
    weights: UtilityWeights,
    max_candidates: int,
) -> JointRevision | None:
    """The best joint candidate (requester's plan + one blocker's yield), or None.

    For each blocker in id order that may yield (connected, has a BSM, not in `not_yielding`) its yield
    candidates are tried least costly first; the first that works is that blocker's finalist. It works when
    the requester's plan (its own, else its best revision) passes against the context with the blocker's
    plan replaced by the yield, and the yield passes against the context plus the requester's plan, with
    the modelled deceleration within the policy. Finalists rank by goal progress, then by the sum of the
    two vehicles' mean speeds over a common window relative to the yielder's own (its loss counted), then
    by blocker id.
    """
    rc = context.for_revision()
    first = rc.effective_step
    last = first + int(round(policy.score_window_s / rc.dt_s))
    target = goal_lane(request, rc.road.lanes_count, rc.road.exit_lane)
    best: tuple[tuple, JointRevision] | None = None
    tried = 0
    memo = RevisionMemo()  # every revision below is of the same request from the same start
    around = _TrafficAround(rc, limits, request.vehicle_id)  # ... against the same traffic but for the yielder
    own_occ = _own_plan_occupancy(request, rc, limits)
    helpless = _helpless(request, rc, limits, memo, set(blockers))
    own_x_m = (rc.bsms.get(request.vehicle_id) or request.observation).x_m  # the same tick as the others' BSMs
    for rank, yielder in enumerate(sorted(set(blockers))):
        bsm = rc.bsms.get(yielder)
        if yielder == request.vehicle_id or yielder in not_yielding or bsm is None or not bsm.connected:
            continue
        if bsm.x_m > own_x_m + limits.vehicle_length_m:
            continue  # slowing opens room ahead of the yielder only: one well ahead of the requester cannot help
        current = rc.active_plan_of(yielder)
        if current is not None:
            occ = rc.plan_occupancies.get(yielder) or active_plan_occupancy(
                current, rc.dt_s, limits, rc.road.lane_width_m
            )
            k = first - occ.start_step
            if 0 <= k < len(occ) and int(occ.lane_lo[k]) != int(occ.lane_hi[k]):
                continue  # a lane change under way is not interrupted
        for label, yplan in yield_plans(bsm.lane, bsm.speed_mps, policy):
            yreq = _yield_request(request, rc, yielder, yplan)
            yactive = active_plan_from(yreq, yplan, rc)
            yocc = active_plan_occupancy(yactive, rc.dt_s, limits, rc.road.lane_width_m)
            decel = -np.diff(yocc.speed_mps) / rc.dt_s if len(yocc) > 1 else np.zeros(1)
            if float(decel.max(initial=0.0)) > policy.max_decel_mps2 + _EPS:
                continue
            tried += 1
            if yielder in helpless:
                continue  # checked, it would fail: the requester conflicts with others than this yielder anyway
            with_yield = _with_plan(rc, yactive, yocc)
            traffic_of = around.for_change(with_yield, yielder)
            if own_occ is not None and _own_plan_passes(request, with_yield, limits, own_occ, traffic_of):
                plan, plan_label = request.plan, "the plan as proposed"
            else:
                result = revise(request, with_yield, limits, weights, max_candidates=max_candidates, memo=memo,
                                traffic_of=traffic_of)
                if result.best is None:
                    continue
                plan, plan_label = finalize(result.best), f"revised: {result.best.candidate.label}"
            ractive = active_plan_from(request, plan, rc)
            rocc = active_plan_occupancy(ractive, rc.dt_s, limits, rc.road.lane_width_m)
            if not validate(yreq, _with_plan(rc, ractive, rocc, without=yielder), limits, plan=yplan, revised=True).ok:
                continue
            loss = bsm.speed_mps - _mean_speed(yocc, first, last)
            found = JointRevision(
                plan, plan_label, yielder, yplan, label, yactive, yocc, _mean_speed(rocc, first, last), loss, 0
            )
            progress = int(target is not None and plan.primitives[-1].target_lane == target)
            key = (progress, round(weights.alpha * found.score, 9), -rank)
            if best is None or key > best[0]:
                best = (key, found)
            break
    if best is None:
        return None
    return replace(best[1], tried=tried)


def arbitrate_jointly(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    reasoner: Reasoner,
    policy: JointPolicy | None,
    not_yielding: frozenset[str] | Callable[[], frozenset[str]],
) -> tuple[Arbitration, JointRevision | None]:
    """Algorithm 1, then (a NACK of the rules reasoner over conflicts, revision allowed, `policy` on) joint revision.

    The requester's own plan or revision always wins when one passes: a vehicle that did not ask is only
    asked when nothing else works. Pure; the arbiter and `redecide` both call this. `not_yielding` may be
    given as a function that makes it: most decisions never search, and so never need it.
    """
    result = arbitrate(request, context, limits, reasoner)
    if (
        policy is None
        or not policy.enabled
        or result.kind != "NACK"
        or not context.allow_revision
        or not result.verdict.conflicts_with
        or (result.reasoner or reasoner.name) != "rules"
        or not hasattr(reasoner, "weights")
    ):
        return result, None
    joint = joint_search(
        request,
        context,
        limits,
        result.verdict.conflicts_with,
        not_yielding() if callable(not_yielding) else not_yielding,
        policy,
        reasoner.weights,
        int(getattr(reasoner, "max_candidates", 32)),  # type: ignore[attr-defined]
    )
    if joint is None:
        return result, None
    joint = replace(joint, alone_reason=result.verdict.reasons[0] if result.verdict.reasons else result.rationale)
    rationale = (
        f"joint revision: {joint.yielder_id} yields ({joint.yield_label}); {joint.plan_label} "
        f"(mean speeds over {policy.score_window_s:.0f} s: "
        f"{request.vehicle_id} {joint.requester_mean_speed_mps:.2f} m/s, "
        f"{joint.yielder_id} loses {joint.yielder_loss_mps:.2f} m/s; {joint.tried} yield candidate(s) tried); "
        f"alone: {result.rationale}"
    )
    return Arbitration("PLAN", joint.plan, rationale, ValidatorVerdict(ok=True)), joint


def directive_of(request: IntentRequest, joint: JointRevision, decided_step: int, effective_step: int) -> Directive:
    """The wire directive for the yielder, with the rationale `/explain` shows for it."""
    return Directive(
        directive_id=directive_id(request.request_id, joint.yielder_id),
        run_id=request.run_id,
        vehicle_id=joint.yielder_id,
        caused_by_request_id=request.request_id,
        caused_by_vehicle_id=request.vehicle_id,
        approved_plan=joint.yield_plan,
        decided_step=decided_step,
        effective_step=effective_step,
        rationale=(
            f"asked to yield to {request.vehicle_id} (request {request.request_id}): {joint.yield_label}. "
            f"Without it no plan of {request.vehicle_id} passed the validator ({joint.alone_reason}); "
            f"with it {request.vehicle_id} gets {joint.plan_label}. Cost to {joint.yielder_id}: "
            f"{joint.yielder_loss_mps:.2f} m/s of mean speed, deceleration within the comfort bound"
        ),
    )
