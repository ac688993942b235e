"""Plan revision (paper §V-B): candidate revisions of a conflicting plan, validated, scored by U = a*v - b*B - g*Phi."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from mindcavs_proto import IntentRequest, Plan, PlanPrimitive, ReachLaneGoal, TakeExitGoal

from .context import ArbiterLimits, ArbitrationContext, StartState, start_state
from .gaps import AlignBounds, gap_alignments
from .occupancy import Occupancy, OccupancyBatch, plan_occupancy_batch, steps
from .traffic import SafetyRules, Traffic
from .validator import (
    TrafficOf,
    build_traffic,
    committed_tail_conflicts,
    exit_reason,
    plan_form_ok,
    reach_m,
    rules_of,
)

DELAYS_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0)  # delays of the first lane change
SPEED_DELTAS_MPS = (2.0, 4.0, -2.0, -4.0)  # gap-opening speed changes, clipped to [0, limit]
OPEN_HOLDS_S = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0)  # how long the gap-opening phase lasts
SPLIT_HOLDS_S = (1.0, 2.0, 3.0)  # hold in each intermediate lane of a multi-lane change
PARTIAL_DELAYS_S = (0.0, 1.0, 2.0)  # delays tried for plans that stop short of the goal
PARTIAL_CRUISE_S = 2.0  # [s] hold in the lane a partial plan stops in
MAX_CANDIDATES = 32
# Gap-aligned candidates are made only when no blind variant fits, and have their own budget
GAP_MAX_CANDIDATES = 16
_EPS = 1e-9


@dataclass(frozen=True)
class UtilityWeights:
    """Weights of the paper's utility U = alpha * v - beta * B - gamma * Phi (docs/arbitration.md)."""

    alpha: float = 1.0  # per m/s of mean speed over the common window
    beta: float = 1.0  # per unnecessary-braking event (speed drop > delta_b within 1 s, nobody within d_conf)
    gamma: float = 2.0  # per unit of proximity penalty Phi in [0, 1]
    delta_b_mps: float = 5.0 / 3.6
    d_conf_m: float = 50.0
    braking_window_s: float = 1.0


@dataclass(frozen=True)
class Candidate:
    """One candidate revision: how it was made, the plan, and how far it gets toward the goal."""

    index: int
    family: str
    label: str
    primitives: tuple[PlanPrimitive | CandidatePrimitive, ...]
    progress: int  # lane changes toward the requested plan's final lane that the candidate completes
    # Every later member of the family drives exactly like this one for the first `prefix_s` seconds
    # (the same hold in the current lane at the same speed, only longer): a conflict of this one
    # before then is a conflict of all of them.
    prefix_s: float = 0.0


@dataclass(frozen=True)
class Scored:
    candidate: Candidate
    plan: Plan
    occupancy: Occupancy
    utility: float
    mean_speed_mps: float
    braking: int
    proximity: float
    goal_time_s: float

    def key(self) -> tuple[float, float, float, int]:
        """Larger is better: progress, utility, earlier goal lane, earlier candidate (deterministic)."""
        return (self.candidate.progress, round(self.utility, 9), -round(self.goal_time_s, 9), -self.candidate.index)


@dataclass(frozen=True)
class RevisionResult:
    """The best validated revision (None: none passed), how many candidates were tried, and who blocked."""

    best: Scored | None
    tried: int
    finalists: tuple[Scored, ...]
    blocking: tuple[str, ...]


def goal_lane(request: IntentRequest, lanes_count: int, exit_lane: int | None) -> int | None:
    goal = request.intent.goal
    if isinstance(goal, ReachLaneGoal):
        return goal.target_lane(lanes_count)
    if isinstance(goal, TakeExitGoal):
        return exit_lane
    return None


class CandidatePrimitive(NamedTuple):
    """A candidate's primitive: the fields of PlanPrimitive without pydantic (dozens are made per request)."""

    target_lane: int
    speed_mps: float
    hold_s: float


def _prim(lane: int, speed: float, hold: float) -> CandidatePrimitive:
    # Candidates are built from already-valid numbers; the winner is rebuilt as a validated Plan (`finalize`).
    return CandidatePrimitive(lane, speed, round(hold, 6))


def generate(
    request: IntentRequest, start: StartState, context: ArbitrationContext, floor_mps: float = 0.0
) -> Iterator[Candidate]:
    """Candidate revisions of the request's plan, family by family, each family in increasing deviation.

    Families: delay the first lane change; change speed (+-2, +-4 m/s within the limits, never below
    `floor_mps`) for a gap-opening phase, then change lanes at that speed; hold in each intermediate lane of a
    multi-lane change; stop short of the final lane (partial progress, with delays). See docs/arbitration.md.
    """
    prims = request.plan.primitives
    lane0 = start.lane
    # lane-change primitives and the lane each leaves from
    change_idx = _change_indices(prims, lane0)
    n_changes = len(change_idx)
    index = 0
    limit = min(context.road.speed_limit_mps, request.intent.constraints.max_speed_mps)
    first_speed = prims[change_idx[0]].speed_mps if change_idx else prims[0].speed_mps

    head_s = sum(p.hold_s for p in prims[: change_idx[0]]) if change_idx else 0.0

    def make(
        family: str, label: str, primitives: list[PlanPrimitive | CandidatePrimitive], progress: int, hold: float = 0.0
    ) -> Candidate:
        nonlocal index
        index += 1
        return Candidate(index, family, label, tuple(primitives), progress, head_s + hold)

    split_at = change_idx[0] if change_idx else 0
    last_change = change_idx[-1] if change_idx else -1

    # 1. delay the first lane change at its own speed
    for hold in DELAYS_S:
        yield make(
            "delay",
            f"delay first lane change by {hold:.1f} s",
            [*prims[:split_at], _prim(lane0, first_speed, hold), *prims[split_at:]],
            n_changes,
            hold,
        )
    # 2. change speed to open a gap, then change lanes at that speed
    seen: set[float] = set()
    for delta in SPEED_DELTAS_MPS:
        # rounded down to 0.1 mm/s so a speed at the limit stays within it
        v = math.floor(min(limit, max(0.0, start.speed_mps + delta)) * 1e4) / 1e4
        if abs(v - start.speed_mps) < 0.5 or v in seen or v < floor_mps - _EPS:
            continue
        seen.add(v)
        for hold in OPEN_HOLDS_S:
            body = [
                CandidatePrimitive(p.target_lane, v, p.hold_s) if i <= last_change else p
                for i, p in enumerate(prims)
                if i >= split_at
            ]
            yield make(
                f"speed {v:.2f}",
                f"{v:.1f} m/s for {hold:.1f} s to open a gap, then change lanes",
                [*prims[:split_at], _prim(lane0, v, hold), *body],
                n_changes,
                hold,
            )
    # 3. split a multi-lane change with holds in the intermediate lanes
    if n_changes >= 2:
        for hold in SPLIT_HOLDS_S:
            out: list[PlanPrimitive | CandidatePrimitive] = []
            for i, p in enumerate(prims):
                out.append(p)
                if i in change_idx[:-1]:
                    out.append(_prim(p.target_lane, p.speed_mps, hold))
            first_change_s = prims[change_idx[0]].hold_s
            yield make("split", f"hold {hold:.1f} s in each intermediate lane", out, n_changes, first_change_s + hold)
    # 4. partial progress: stop m < n lane changes toward the goal, with delays
    for m in range(n_changes - 1, 0, -1):
        stop = change_idx[m - 1]
        reached = prims[stop].target_lane
        for delay in PARTIAL_DELAYS_S:
            head = [*prims[:split_at], _prim(lane0, first_speed, delay)] if delay > 0 else list(prims[:split_at])
            body = list(prims[split_at : stop + 1])
            yield make(
                "partial",
                f"go {m} of {n_changes} lanes" + (f" after {delay:.1f} s" if delay else ""),
                [*head, *body, _prim(reached, prims[stop].speed_mps, PARTIAL_CRUISE_S)],
                m,
                delay,
            )


class RevisionMemo:
    """What revising one request computes that does not depend on the other vehicles' plans, kept for reuse.

    Joint revision revises the same request against a dozen contexts that differ only in one vehicle's
    plan: the candidates, their well-formedness, their occupancies and the exit check are the same in all
    of them (they depend on the request, its start state, the road and the limits). A memo serves one
    request and start only: a call with others recomputes (and takes the memo over).
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self.candidates: list[Candidate] = []
        # plan_form_ok by the candidate's primitives (all it reads besides the request, start, road and limits)
        self.form_ok: dict[tuple, bool] = {}
        self.eligible: dict[int, bool] = {}
        self.gaps: dict[tuple, list] = {}  # `gap_alignments`' per-hold alignments (keyed by what they are made of)
        # occupancy batches and their exit checks, by `_batch_key` of the candidates they were made of
        self.batches: dict[tuple, tuple[OccupancyBatch, list[int]]] = {}

    def candidates_for(
        self, request: IntentRequest, start: StartState, context: ArbitrationContext, limits: ArbiterLimits
    ) -> list[Candidate]:
        key = (request, start, context.road, context.dt_s, limits)
        old = self._key
        same = old is not None and all(old[i] is key[i] for i in (0, 2, 3, 4))  # by identity, the start by value
        if not (same and _same_start(old[1], start)):
            self._key = key
            floor_mps = limits.revision_floor_mps(start.speed_mps)
            self.candidates = list(generate(request, start, context, floor_mps))
            self.form_ok, self.eligible, self.gaps, self.batches = {}, {}, {}, {}
        return self.candidates

    def for_gap_candidates(self) -> RevisionMemo:
        """A memo for one revise's gap-aligned candidates, sharing the form checks and batches with this one.

        Gap candidates are read off that revise's traffic, so they and their outcomes are its own (a fresh
        memo: new candidate indices). What depends only on their primitives is not: the same alignments, so
        the same primitives, come back for traffics that differ in one vehicle. (A shared batch also lets a
        yield's traffic reuse its conflict answers: `Traffic.with_row`.)
        """
        out = RevisionMemo()
        out.form_ok, out.batches = self.form_ok, self.batches
        return out


def _batch_key(candidates: list[Candidate]) -> tuple:
    """What an occupancy batch of `candidates` is made of besides a memo's start: their primitives, with the
    signs of their speeds (0.0 == -0.0 as keys, but they are not the same input)."""
    return tuple((c.primitives, tuple(math.copysign(1.0, p.speed_mps) for p in c.primitives)) for c in candidates)


def _same_start(a: StartState, b: StartState) -> bool:
    # equal numbers of the same sign (0.0 == -0.0, but they are not the same input)
    return (
        a.step == b.step
        and a.lane == b.lane
        and all(
            x == y and math.copysign(1.0, x) == math.copysign(1.0, y)
            for x, y in ((a.sim_time_s, b.sim_time_s), (a.x_m, b.x_m), (a.speed_mps, b.speed_mps))
        )
    )


def revise(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    weights: UtilityWeights = UtilityWeights(),
    *,
    max_candidates: int = MAX_CANDIDATES,
    memo: RevisionMemo | None = None,
    traffic_of: TrafficOf | None = None,
) -> RevisionResult:
    """Search candidate revisions against `context` (already at the PLAN effective step); pick the best.

    Within each family only the first candidate that passes the validator is kept (the least deviation
    that works), and its utility is computed over one window common to all candidates. Families are
    searched in a fixed order (faster first); a family whose best possible utility (alpha times the
    highest speed it can reach) cannot beat the best finalist of the same progress is skipped, and
    partial-progress families only run if no complete one passed. Finalists are ranked by `Scored.key`.
    At most `max_candidates` candidates are validated. `memo` keeps what does not depend on the other
    vehicles' plans for the next call with the same request and start (see `RevisionMemo`). `traffic_of`
    builds the other vehicles' traffic as `build_traffic` would (see `validator.check`).
    """
    start = start_state(request, context)
    memo = memo if memo is not None else RevisionMemo()
    candidates = memo.candidates_for(request, start, context, limits)
    max_extension_s = limits.max_revision_extension_s
    horizon_cap_s = request.intent.horizon_s + max_extension_s
    first, window_end, traffic = _revision_traffic(request, context, limits, start, candidates, traffic_of)
    families = _families_of(candidates)
    order = sorted(families, key=lambda f: (-f[1], _family_rank(f[0]), f[0]))
    rules = rules_of(limits)
    outcomes = _Outcomes(request, families, order, start, context, limits, traffic, rules, horizon_cap_s, memo)
    search = _Search(start, context, limits, traffic, weights, window_end)
    complete = _changes_of(request, start)
    whole = [f for f in order if f[1] >= complete]
    search.run(whole, families, outcomes, max_candidates)
    if search.best is None and complete > 0:
        # None of the blind variants fits: aim at the gaps the predicted traffic leaves in the next lane
        gap_candidates = list(_gap_candidates(request, start, context, limits, traffic, rules, len(candidates),
                                              memo.gaps))
        gap_families = _families_of(gap_candidates)
        gap_order = sorted(gap_families, key=lambda f: -f[1])
        # gap candidates depend on the other vehicles' predictions: never memoised across contexts
        gap_outcomes = _Outcomes(request, gap_families, gap_order, start, context, limits, traffic, rules,
                                 horizon_cap_s, memo.for_gap_candidates())
        search.run([f for f in gap_order if f[1] >= complete], gap_families, gap_outcomes, GAP_MAX_CANDIDATES)
        if search.best is None:
            search.run([f for f in order if f[1] < complete], families, outcomes, max_candidates)
            search.run([f for f in gap_order if f[1] < complete], gap_families, gap_outcomes, GAP_MAX_CANDIDATES)
    else:
        search.run([f for f in order if f[1] < complete], families, outcomes, max_candidates)
    return RevisionResult(search.best, search.tried_total, tuple(search.finalists), tuple(search.blocking))


def _families_of(candidates: list[Candidate]) -> dict[tuple[str, int], list[Candidate]]:
    families: dict[tuple[str, int], list[Candidate]] = {}
    for cand in candidates:
        families.setdefault((cand.family, cand.progress), []).append(cand)
    return families


def changes_lanes(request: IntentRequest, start: StartState) -> bool:
    """Whether the requested plan changes lanes from the start lane (then gap-aligned candidates may be made)."""
    return _changes_of(request, start) > 0


def _changes_of(request: IntentRequest, start: StartState) -> int:
    """Lane changes in the requested plan from the start lane (the progress of a complete revision)."""
    return len(_change_indices(request.plan.primitives, start.lane))


def _change_indices(prims: tuple[PlanPrimitive, ...], lane0: int) -> list[int]:
    """Indices of the primitives that change lanes, starting from `lane0`."""
    out, lane = [], lane0
    for i, p in enumerate(prims):
        if p.target_lane != lane:
            out.append(i)
            lane = p.target_lane
    return out


class _Search:
    """The revision search's state across the families it is run over: best, finalists, blockers, tries."""

    def __init__(self, start: StartState, context: ArbitrationContext, limits: ArbiterLimits, traffic: Traffic,
                 weights: UtilityWeights, window_end: int) -> None:
        self.start, self.context, self.limits, self.traffic = start, context, limits, traffic
        self.weights, self.window_end = weights, window_end
        self.best: Scored | None = None
        self.finalists: list[Scored] = []
        self.blocking: dict[str, None] = {}
        self.tried_total = 0
        # Per outcomes table (each has its own candidate budget), keyed by the table itself: an id() key could be
        # reused by a table made after an earlier one was freed, and hand it that table's spent budget.
        self._tried: dict[_Outcomes, int] = {}

    def run(self, order: list[tuple[str, int]], families: dict[tuple[str, int], list[Candidate]],
            outcomes: _Outcomes, max_candidates: int) -> None:
        """Search `order`'s families (the loop of `revise`), within `max_candidates` tries for `outcomes`."""
        start, context, limits, weights = self.start, self.context, self.limits, self.weights
        tried = self._tried.get(outcomes, 0)
        for fam in order:
            members = families[fam]
            best = self.best
            if best is not None:
                if fam[1] < best.candidate.progress:
                    break  # a revision with more progress passed; less progress always ranks below it
                bound = weights.alpha * max(start.speed_mps, *(p.speed_mps for c in members for p in c.primitives))
                if bound < best.utility - 1e-9:
                    continue
            for cand in members:
                if tried >= max_candidates:
                    break
                if not outcomes.eligible(cand):
                    continue
                tried += 1
                self.tried_total += 1
                outcome = outcomes.get(cand, max_candidates - tried + 1)
                if outcome is None:
                    continue  # not well-formed or feasible, or it enters the exit lane outside the exit
                ids, first_hit = outcome
                if ids:
                    for v in ids:
                        self.blocking.setdefault(v, None)
                    if first_hit is not None and first_hit < steps(cand.prefix_s, context.dt_s):
                        break  # the later members drive the same way up to there: they conflict there too
                    continue
                own = outcomes.occupancy(cand)
                tail = committed_tail_conflicts(own, context, limits, outcomes.request.vehicle_id)
                if tail:  # conflict-free itself, but it would end in the way of a plan of D still running
                    for c in tail:
                        self.blocking.setdefault(c.vehicle_id, None)
                    continue
                plan = Plan.model_construct(primitives=cand.primitives)
                scored = _scored(cand, plan, own, self.traffic, weights, limits.d_safe_m, self.window_end)
                self.finalists.append(scored)
                if self.best is None or scored.key() > self.best.key():
                    self.best = scored
                break
        self._tried[outcomes] = tried


def _gap_candidates(
    request: IntentRequest,
    start: StartState,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    traffic: Traffic,
    rules: SafetyRules,
    first_index: int,
    gap_memo: dict | None = None,
) -> Iterator[Candidate]:
    """Candidates that align with a gap of the next lane first (`gaps.gap_alignments`), then follow the plan.

    The aligning phase replaces any head of the plan before its first lane change; the lane changes run at the
    gap's speed (within the acceleration bound of each primitive's hold), what follows the last change is kept.
    A multi-lane plan also gets a one-lane variant (partial progress) that cruises on in the gap.
    """
    prims = request.plan.primitives
    change_idx = _change_indices(prims, start.lane)
    if not change_idx:
        return
    first, last = change_idx[0], change_idx[-1]
    constraints = request.intent.constraints
    accel = min(limits.accel_limit_mps2, constraints.max_accel_mps2)
    decel = min(limits.accel_limit_mps2, constraints.max_decel_mps2)
    cap = math.floor(min(context.road.speed_limit_mps, constraints.max_speed_mps) * 1e4) / 1e4
    bounds = AlignBounds(start.x_m, start.speed_mps, cap, accel, decel, context.dt_s,
                         limits.revision_floor_mps(start.speed_mps))
    dynamics = limits.dynamics(context.road.lane_width_m)
    index = first_index
    for align in gap_alignments(traffic, prims[first].target_lane, bounds, rules, dynamics, memo=gap_memo):
        hold_change = prims[first].hold_s
        bound = (accel if align.gap_speed_mps > align.speed_mps else decel) * hold_change
        gap_v = math.floor(min(cap, max(0.0, align.speed_mps - bound, min(align.speed_mps + bound,
                                                                             align.gap_speed_mps))) * 1e4) / 1e4
        head = _prim(start.lane, align.speed_mps, align.hold_s)
        body = [CandidatePrimitive(p.target_lane, gap_v, p.hold_s) if i <= last else p
                for i, p in enumerate(prims) if i >= first]
        between = ", ".join(v for v in (align.behind_id, align.ahead_id) if v) or "nobody"
        label = (f"{align.speed_mps:.1f} m/s for {align.hold_s:.1f} s to meet the gap at {between} in lane "
                 f"{prims[first].target_lane}, then change lanes at {gap_v:.1f} m/s")
        index += 1
        yield Candidate(index, "gap", label, (head, *body), len(change_idx))
        if len(change_idx) >= 2:
            index += 1
            yield Candidate(index, "gap", label + " and stay there",
                            (head, CandidatePrimitive(prims[first].target_lane, gap_v, prims[first].hold_s),
                             _prim(prims[first].target_lane, gap_v, PARTIAL_CRUISE_S)), 1)


def _revision_traffic(
    request: IntentRequest,
    context: ArbitrationContext,
    limits: ArbiterLimits,
    start: StartState,
    candidates: list[Candidate],
    traffic_of: TrafficOf | None = None,
) -> tuple[int, int, Traffic]:
    """The window every candidate is checked over, and the other vehicles packed over it."""
    max_len_s = max((sum(p.hold_s for p in c.primitives) for c in candidates), default=0.0)
    first = start.step
    window_end = first + int(round((max_len_s + limits.lane_change_s) / context.dt_s)) + 1
    limit = max(context.road.speed_limit_mps, start.speed_mps)
    reach = reach_m(limits, context, limit)
    s_range = (start.x_m - reach, start.x_m + limit * (window_end - first) * context.dt_s + reach)
    if traffic_of is not None:
        return first, window_end, traffic_of(first, window_end, s_range)
    return first, window_end, build_traffic(context, limits, request.vehicle_id, first, window_end, s_range=s_range)


def candidate_conflicts(
    request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits, memo: RevisionMemo
) -> list[frozenset[str]]:
    """Who each candidate revision that could pass (eligible, well-formed, exit-wise fine) conflicts with.

    The conflict check of `revise`, over every such candidate at once.
    Against a context that differs only in vehicle B's plan a candidate still conflicts with every vehicle
    but B it conflicts with here (their predictions are the same): joint revision uses this to skip the
    blockers whose yield cannot let any candidate pass.
    """
    start = start_state(request, context)
    candidates = memo.candidates_for(request, start, context, limits)
    _first, _end, traffic = _revision_traffic(request, context, limits, start, candidates)
    horizon_cap_s = request.intent.horizon_s + limits.max_revision_extension_s
    outcomes = _Outcomes(request, {}, [], start, context, limits, traffic, rules_of(limits), horizon_cap_s, memo)
    possible = [c for c in candidates if outcomes._is_eligible(c)]
    outcomes._evaluate(possible)  # (a candidate that is not well-formed or enters the exit outside it: None)
    return [frozenset(outcomes._done[c.index][0]) for c in possible if outcomes._done.get(c.index) is not None]


class _Outcomes:
    """What checking each candidate gives (conflicting ids, first conflicting sample), made on demand.

    The search needs a candidate's outcome only when it tries it, but building and checking candidates
    one by one repeats numpy's per-call overhead dozens of times. So outcomes are made in waves of
    candidates built and checked together (`plan_occupancy_batch`, `Traffic.conflicting_batch`: the same
    numbers bit for bit, so the same outcomes), and the search (order, early exits, skipped families,
    the `tried` count) runs unchanged over them. A wave holds what the search is likely to try next:
    the first member of each family not yet looked at (most families end at their first member, with
    a conflict that all later members share), and all remaining members of each family whose members
    so far conflicted without ending it, as far as the candidate budget reaches.
    """

    def __init__(
        self,
        request: IntentRequest,
        families: dict[tuple[str, int], list[Candidate]],
        order: list[tuple[str, int]],
        start: StartState,
        context: ArbitrationContext,
        limits: ArbiterLimits,
        traffic: Traffic,
        rules: SafetyRules,
        horizon_cap_s: float,
        memo: RevisionMemo,
    ) -> None:
        self.request, self.start = request, start
        self.memo = memo
        self.context, self.limits, self.traffic, self.rules = context, limits, traffic, rules
        self.horizon_cap_s = horizon_cap_s
        self._order = order
        self._family_of = {c.index: key for key, members in families.items() for c in members}
        # (whether a candidate may be tried depends on it and the request alone: kept in the memo)
        known = memo.eligible
        self._eligible = {}
        for members in families.values():
            for c in members:
                ok = known.get(c.index)
                if ok is None:
                    ok = known[c.index] = self._is_eligible(c)
                self._eligible[c.index] = ok
        # the members the search may try, per family, in search order
        self._members = {key: [c for c in members if self._eligible[c.index]] for key, members in families.items()}
        self._done: dict[int, tuple[tuple[str, ...], int | None] | None] = {}
        self._rows: dict[int, tuple[OccupancyBatch, int]] = {}  # where each checked candidate's occupancy is

    def _is_eligible(self, cand: Candidate) -> bool:
        if len(cand.primitives) > self.limits.max_primitives:
            return False
        duration = sum(p.hold_s for p in cand.primitives)
        return not (duration > self.horizon_cap_s + _EPS or duration > self.limits.max_horizon_s + _EPS)

    def eligible(self, cand: Candidate) -> bool:
        """Whether the search tries (and counts) this candidate at all."""
        return self._eligible[cand.index]

    def get(self, cand: Candidate, budget: int) -> tuple[tuple[str, ...], int | None] | None:
        """The outcome of `cand`; `budget`: how many candidates the search may still try, this one included."""
        if cand.index not in self._done:
            self._evaluate(self._wave(cand, budget))
        return self._done[cand.index]

    def _ends_family(self, cand: Candidate) -> bool:
        outcome = self._done[cand.index]
        if outcome is None:
            return False
        ids, first_hit = outcome
        return not ids or (first_hit is not None and first_hit < steps(cand.prefix_s, self.context.dt_s))

    def _wave(self, cand: Candidate, budget: int) -> list[Candidate]:
        wave: list[Candidate] = []
        key = self._family_of[cand.index]
        count = 0
        for fam in self._order[self._order.index(key) :]:
            members = self._members[fam]
            if fam == key:
                members = members[members.index(cand) :]
            opened = any(m.index in self._done for m in self._members[fam])
            for m in members:
                if count >= budget:
                    return wave
                count += 1
                if m.index in self._done:
                    if self._ends_family(m):
                        break
                    continue
                wave.append(m)
                if not opened:
                    break  # only its first member for now
        return wave

    def _evaluate(self, todo: list[Candidate]) -> None:
        request, start, context, limits = self.request, self.start, self.context, self.limits
        formed: list[Candidate] = []
        extension_s = limits.max_revision_extension_s
        form_ok = self.memo.form_ok
        for cand in todo:
            ok = form_ok.get(cand.primitives)
            if ok is None:
                ok = form_ok[cand.primitives] = plan_form_ok(
                    request, cand.primitives, start, context, limits, horizon_extension_s=extension_s
                )
            if ok:
                formed.append(cand)
            else:
                self._done[cand.index] = None
        if not formed:
            return
        # the occupancies and the exit check of the very same candidates from the very same start: memoised
        made = self.memo.batches.get(key := _batch_key(formed))
        if made is None:
            batch = plan_occupancy_batch(
                [c.primitives for c in formed],
                start.x_m,
                start.lane,
                start.speed_mps,
                start.sim_time_s,
                context.dt_s,
                limits.dynamics(context.road.lane_width_m),
            )
            keep = list(range(len(formed)))
            if context.road.exit is not None and context.road.exit_lane is not None:
                keep = [i for i in keep if not exit_reason(batch.row(i), context)]
            made = self.memo.batches[key] = (batch, keep)
        batch, keep = made
        full = batch
        for cand in formed:
            self._done[cand.index] = None
        if not keep:
            return
        if batch.start_step == self.traffic.first_step:
            if len(keep) < len(formed):
                batch = batch.subset(np.asarray(keep))
            results = self.traffic.conflicting_batch(batch, self.rules)
        else:  # not the window the batch check assumes: one candidate at a time
            results = [self.traffic.conflicting(full.row(i), self.rules) for i in keep]
        for i, (ids, first_hit) in zip(keep, results, strict=True):
            self._done[formed[i].index] = (ids, first_hit)
            self._rows[formed[i].index] = (full, i)

    def occupancy(self, cand: Candidate) -> Occupancy:
        """The occupancy of a candidate whose outcome was made (and passed the exit check)."""
        batch, i = self._rows[cand.index]
        return batch.row(i)


def _family_rank(family: str) -> tuple[int, float]:
    # speed-ups first (fastest first), then delay, split, slow-downs (mildest first), partial
    if family.startswith("speed "):
        v = float(family.split()[1])
        return (0, -v) if v > 0 else (3, -v)
    return {"delay": (1, 0.0), "split": (2, 0.0)}.get(family, (4, 0.0))


def _scored(
    cand: Candidate,
    plan: Plan,
    own: Occupancy,
    traffic: Traffic,
    w: UtilityWeights,
    d_safe_m: float,
    window_end: int,
) -> Scored:
    """U = alpha * mean speed - beta * unnecessary braking events - gamma * proximity, over the common window."""
    occ = own.extended_to(window_end)
    span_s = max(occ.dt_s, (len(occ) - 1) * occ.dt_s)
    mean_v = float(occ.s_m[-1] - occ.s_m[0]) / span_s
    d_min = traffic.min_distance(occ)
    lag = max(1, int(round(w.braking_window_s / occ.dt_s)))
    drops = np.zeros(len(occ), dtype=bool)
    if len(occ) > lag:
        drops[lag:] = (occ.speed_mps[:-lag] - occ.speed_mps[lag:]) > w.delta_b_mps + _EPS
    braking = _count_events(drops & (d_min > w.d_conf_m))
    phi = float(np.clip((2 * d_safe_m - d_min) / d_safe_m, 0.0, 1.0).mean())
    utility = w.alpha * mean_v - w.beta * braking - w.gamma * phi
    return Scored(cand, plan, own, utility, mean_v, braking, phi, _goal_time(own))


def _goal_time(own: Occupancy) -> float:
    # first sample from which the vehicle is in its final lane for good
    final = int(own.lane_hi[-1])
    single = (own.lane_lo == final) & (own.lane_hi == final)
    not_there = np.flatnonzero(~single)
    idx = int(not_there[-1]) + 1 if not_there.size else 0
    return idx * own.dt_s


def _count_events(mask: np.ndarray) -> int:
    """Number of runs of True (one braking manoeuvre is one event, however many samples it spans)."""
    if not mask.any():
        return 0
    return int(np.count_nonzero(mask[1:] & ~mask[:-1]) + int(mask[0]))


def finalize(scored: Scored) -> Plan:
    """The chosen candidate as a fully validated Plan model."""
    return Plan(
        primitives=tuple(
            PlanPrimitive(target_lane=p.target_lane, speed_mps=p.speed_mps, hold_s=p.hold_s)
            for p in scored.candidate.primitives
        )
    )
