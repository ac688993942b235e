"""Safety filter under every command: a soft horizon-10 longitudinal MPC solved with OSQP, and a lateral gate.

Every mode (ia, fcfs, mind, marl) passes its (target lane, target speed) through `SafetyFilter.filter` before the
command goes out (paper §IV-A: "a soft MPC-based safety filter that enforces control-barrier-style constraints
(minimum gap and bounded acceleration)"). Pure: no Zenoh, deterministic, unit-tested directly.

Longitudinal part. The conductor's speed controller turns a target speed u into a = (u - v) / tau (tau = 0.6 s,
bounded to ±MAX_ACCEL_MPS2). Over one step dt with u held, that first-order lag is integrated exactly (zero-order
hold), so speed and position over the horizon are affine in the N target speeds u_0..u_{N-1}:

    v_{k+1} = u_k + (v_k - u_k) e,           e = exp(-dt / tau)
    x_{k+1} = x_k + u_k dt + (v_k - u_k) tau (1 - e)

Vehicles ahead (centre strictly ahead, occupying any lane the ego occupies or is steering into) are predicted at
constant speed. For k = 1..N the centre distance to each must stay above the gap D_j + h v_k (D_j = max(d_safe,
half the two lengths) + margin, h a time headway), and at k = N also above D_j + h v_N + c_T (v_N - v_j), a
linear, conservative stand-in for the braking distance (v_N - v_j)^2 / (2 b) that lets a 1 s horizon see a slow
leader early (c_T = max closing speed / (2 b), valid for closing speeds up to that bound).

Side vehicles: lanes are 4 m apart and d_safe is a 5 m *Euclidean* centre distance, so drawing level with a vehicle
in the next lane counts as a gap violation although the two bodies are 2 m apart sideways. Whether the ego may pass
a vehicle ahead of it one lane over (dy < d_safe + margin) is decided on lateral clearance and on what not passing
would cost (`_side`); it is kept ahead by sqrt((d_safe + margin)^2 - dy^2):
- body closer sideways than `min_lateral_clearance_m` (it drifts toward the ego's lane): a side row, never passed;
- at least d_safe + `lateral_pass_margin_m` away sideways: passed. Lateral clearance makes that the usual case
  between connected vehicles: each one that keeps its lane drives `clearance_shift_m` off its centre line, away
  from a vehicle one lane over that it is or will soon be level with (`lateral_offset`, sent in the control), so
  two of them pass 5.4 m apart (the body still 0.3 m inside the lane line);
- slower than `pass_below_share` (half) of the speed the ego's own lane allows (its desired speed, or a slower
  vehicle ahead in its lane within `pass_lookahead_s` at that speed): passed (no constraint). In a jam that holds
  every lane, passing a crawling neighbour gains nothing and crawls level with it for seconds;
- otherwise, the ego outside that distance: a side row (it is not passed); inside it and clearly behind
  (`level_tolerance_m`, a few sigma of perception noise): the desired speed is capped so the ego drops back at
  most to that share of the speed its lane allows; level within the tolerance: nothing.
A vehicle ahead one lane over whose turn signal points into a lane the ego occupies (and which is clearly ahead)
is given the gap its change needs instead: the desired speed is capped until it is (half the two lengths + d_safe +
margin + the progress its change costs) ahead, never below that share of what the lane allows. Without it the ego
would sit in the side row, 4-5 m behind, inside that vehicle's gate, and follow it whatever it did: neither moved.
Why: a hard "never pass" braked a vehicle to whatever its neighbour did, so one slowed vehicle slowed every lane
beside it, and two vehicles level with each other (each, with noise, seeing the other ahead) braked each other to a
standstill, as hard as the slack allowed.

Since only the right-hand sides depend on which vehicles are ahead, all leaders fold into one row per step and kind
(the tightest bound), so the constraint matrix never changes: OSQP factorises once and each step only updates q, l
and u, warm-started from the previous solution. Every gap row has a slack (L1 + quadratic penalty, an exact
penalty: zero whenever the gaps can be kept), so the QP always has a solution; when they cannot, the least
violation is maximal braking.

The accelerations are bounded by rows |u_k - v_k| <= tau * a_max. The objective tracks the desired speed
(and smooths the u sequence). The answer is u_0, never above the desired speed: the filter only ever slows down.

Fast path: when the desired command kept for the whole horizon already satisfies every row (in particular when
nothing is ahead), the desired speed is returned unchanged without solving, so free driving is not affected at all.

Lateral part: the commanded lane is at most one from the reported lane (a policy naming a lane two over gets the
next one first). Gate: a lane change is never *started* into a lane where a vehicle there would come within
d_safe + gate margin (centre distance, constant speeds over `gate_horizon_s`), whose bumper gap to the ego is under
d_safe or would be within `gate_ttc_s` at the current speeds, or, ahead, could not be
braked for: the command keeps the current lane for that step instead, and the policy's status is left as it is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import osqp
import scipy.sparse as sp
from mindcavs_proto import (
    BSM,
    LANE_CHANGE_S,
    MAX_ACCEL_MPS2,
    VEHICLE_LENGTH_M,
    VEHICLE_WIDTH_M,
    Observation,
    RoadSpec,
    lane_change_x_loss_m,
)

from .lanes import bsm_lanes, ego_lanes, lane_centre_y_m, signals_into, valid_lane

_INF = 1e30  # OSQP clips to its own OSQP_INFTY
_TOL = 1e-6  # [m] feasibility tolerance of the fast path
_SPEED_DECIMALS = 4  # 0.1 mm/s: same rounding as the BSMs; also makes warm- and cold-started answers identical


@dataclass(frozen=True)
class FilterParams:
    """Model, safety envelope and weights of the filter (see docs/vehicle.md for the choices)."""

    horizon: int = 10  # N steps
    dt_s: float = 0.1  # [s] step of the lockstep
    speed_tau_s: float = 0.6  # [s] conductor's speed controller: a = (u - v) / tau
    max_accel_mps2: float = MAX_ACCEL_MPS2  # [m/s^2] world's bound, both directions
    max_decel_mps2: float = MAX_ACCEL_MPS2
    d_safe_m: float = 5.0  # [m] centre distance that counts as a gap violation (the scenario's d_safe)
    margin_m: float = 1.0  # [m] kept on top of d_safe
    time_headway_s: float = 0.5  # [s] below the arbiter's 0.8 s and the governor's 1.5 s: a net, not a car follower
    terminal_decel_mps2: float = MAX_ACCEL_MPS2  # [m/s^2] braking the terminal row budgets for
    max_closing_mps: float = 14.0  # [m/s] closing speed up to which the terminal row bounds the braking distance
    w_track: float = 1.0  # per (m/s)^2 of u_k - desired
    w_smooth: float = 0.5  # per (m/s)^2 of u_k - u_{k-1}
    w_slack_lin: float = 1.0e3  # per m of gap violation (exact penalty)
    w_slack_quad: float = 1.0e2  # per m^2 of gap violation
    min_lateral_clearance_m: float = 1.0  # [m] between the bodies of two vehicles one lane apart: passing is fine
    # a side vehicle slower than this share of the speed the ego's lane allows is passed, and dropping back behind one
    # never asks for less than it: one slowed vehicle cannot drag the lanes beside it below half their speed
    pass_below_share: float = 0.5
    pass_lookahead_s: float = 3.0  # [s] a same-lane vehicle this far ahead (at the desired speed) bounds the pass speed
    level_tolerance_m: float = 1.0  # [m] a side vehicle less than this ahead is level: not followed (noise is 0.3 m)
    side_close_s: float = 2.0  # [s] time constant of settling behind a side vehicle that is followed
    # [s] time constant of dropping back behind a vehicle ahead one lane over that signals into the ego's lane
    # (courtesy: the gap its lane change needs, instead of the side row it would otherwise be kept in)
    courtesy_close_s: float = 2.0
    gate_margin_m: float = 0.5  # [m] on top of d_safe for the lateral gate
    gate_horizon_s: float = 1.0  # [s] "immediate": constant-speed look-ahead of the lateral gate
    # A change is not started where, in the new lane, the bumper gap to the vehicle ahead or behind is under d_safe,
    # or would be within `gate_ttc_s` at the speeds of now (the time the follower needs to see the change and react,
    # which runs while the change itself takes 2.5 s; a follower's closing speed is against the slower of the ego's
    # speed and what its lanes allow it, since it is about to slow to that): what the lane-aware conflict
    # metric counts. An approved plan leaves far more (the arbiter's headway rule); this catches a vehicle that did
    # not get where its plan said (held back, or a neighbour that braked) before it cuts in.
    gate_ttc_s: float = 2.0
    # Lateral clearance: a vehicle that keeps its lane moves this far from its lane's centre, away from a vehicle one
    # lane over that it is, or within `clearance_lead_s` will be, level with (two connected vehicles doing so are
    # 4 + 2 * 0.7 = 5.4 m apart: the world's steering settles 0.6 m of a shift in ~1.2 s, measured); a side vehicle
    # at least `d_safe_m + lateral_pass_margin_m` away sideways is passed (centre distance never under d_safe).
    # 0 switches both off.
    clearance_shift_m: float = 0.7
    clearance_lead_s: float = 2.0
    clearance_release_m: float = 2.0  # [m] a shift is held this much longer than it is started (no flapping)
    lateral_pass_margin_m: float = 0.2
    # [m/s] a shift moving sideways slower than this has arrived (what the lane-aware metric counts as not heading
    # into the next lane)
    clearance_settled_mps: float = 0.1
    ego_length_m: float = VEHICLE_LENGTH_M
    ego_width_m: float = VEHICLE_WIDTH_M

    @property
    def terminal_coeff_s(self) -> float:
        """c_T of the terminal row: (v - v_L)^2 / (2 b) <= c_T (v - v_L) for 0 <= v - v_L <= max_closing_mps."""
        return self.max_closing_mps / (2 * self.terminal_decel_mps2)


DEFAULT_FILTER = FilterParams()


@dataclass(frozen=True)
class FilterInfo:
    """What the filter did at one step (for logs and counters; `solve_time_s` is wall clock, everything else is
    deterministic)."""

    desired_lane: int
    desired_speed_mps: float
    leaders: int = 0  # vehicles ahead that were constraints
    active: bool = False  # the QP was solved (the desired command would have broken a gap row)
    speed_reduced: bool = False  # the output speed is below the desired one
    side_holder: str | None = None  # settled vehicle in the next lane the ego stays behind (desired speed capped)
    lane_held: bool = False  # the lateral gate kept the current lane instead of starting a change
    gate_blocker: str | None = None  # vehicle that made the gate hold the lane
    max_slack_m: float = 0.0  # largest gap violation the answer accepts (0 when the gaps can be kept)
    solver_status: str = "not_run"
    iterations: int = 0
    solve_time_s: float = 0.0


@dataclass(frozen=True)
class _Leader:
    vehicle_id: str
    dx_m: float  # centre distance ahead of the ego now
    speed_mps: float
    gap_m: float  # D_j: centre distance to keep (before the headway term, for vehicles in the ego's lanes)
    side: bool = False  # in a lane next to the ego's: only "do not draw level" applies


class SafetyFilter:
    """Filters (lane, speed) commands on one road; one instance per vehicle, `reset()` at the start of each run.

    `warm_start=False` solves every QP from scratch (used to check that warm starting does not change answers).
    """

    def __init__(self, road: RoadSpec, params: FilterParams = DEFAULT_FILTER, *, warm_start: bool = True) -> None:
        if params.horizon < 1 or params.dt_s <= 0 or params.speed_tau_s <= 0:
            raise ValueError(f"invalid filter parameters: {params}")
        self.params = params
        self.road = road
        self._warm_start = warm_start
        self._build()
        self.reset()

    # --- problem set-up (once) -----------------------------------------------------------------------------

    def _build(self) -> None:
        p = self.params
        n = p.horizon
        e = math.exp(-p.dt_s / p.speed_tau_s)
        g = p.speed_tau_s * (1 - e)
        # v = Av * v0 + Bv @ u and x = Ax * v0 + Bx @ u for k = 0..N (ego-relative positions, x_0 = 0)
        av = np.zeros(n + 1)
        bv = np.zeros((n + 1, n))
        ax = np.zeros(n + 1)
        bx = np.zeros((n + 1, n))
        av[0] = 1.0
        for k in range(n):
            av[k + 1] = e * av[k]
            bv[k + 1] = e * bv[k]
            bv[k + 1, k] += 1 - e
            ax[k + 1] = ax[k] + g * av[k]
            bx[k + 1] = bx[k] + g * bv[k]
            bx[k + 1, k] += p.dt_s - g
        self._av, self._bv, self._ax, self._bx = av, bv, ax, bx
        h, c_t = p.time_headway_s, p.terminal_coeff_s

        # Variables z = [u_0..u_{N-1}, s_1..s_N]. Rows:
        #   gap k (k=1..N):   -x_k - h v_k + s_k                >= l  (leaders fold into l)
        #   terminal:         -x_N - (h + c_T) v_N + s_N        >= l
        #   side k (k=1..N):  -x_k + s_k                        >= l  (next-lane vehicles ahead)
        #   accel k (0..N-1): u_k - v_k in [-tau b, tau a]      (v_k's v0 part moves into the bounds)
        #   u_k >= 0, s_k >= 0
        eye_n = np.eye(n)
        gap_u = -(bx[1:] + h * bv[1:])
        term_u = -(bx[n] + (h + c_t) * bv[n])[None, :]
        side_u = -bx[1:]
        acc_u = eye_n - bv[:n]
        a_u = np.vstack([gap_u, term_u, side_u, acc_u, eye_n, np.zeros((n, n))])
        term_s = np.zeros((1, n))
        term_s[0, n - 1] = 1.0
        a_s = np.vstack([eye_n, term_s, eye_n, np.zeros((n, n)), np.zeros((n, n)), eye_n])
        self._a = sp.csc_matrix(np.hstack([a_u, a_s]))
        self._m = self._a.shape[0]
        self._n = 2 * n
        self._t_s = p.dt_s * np.arange(1, n + 1)  # the horizon's sample times after now
        # Constant parts of the bounds that multiply v0
        self._gap_v0 = ax[1:] + h * av[1:]
        self._term_v0 = ax[n] + (h + c_t) * av[n]
        self._side_v0 = ax[1:]
        self._acc_v0 = av[:n]

        diff = np.diff(eye_n, axis=0)  # (u_{k+1} - u_k) rows
        p_u = 2 * (p.w_track * eye_n + p.w_smooth * diff.T @ diff)
        p_s = 2 * p.w_slack_quad * eye_n
        self._p = sp.csc_matrix(np.block([[p_u, np.zeros((n, n))], [np.zeros((n, n)), p_s]]))
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._p, np.zeros(self._n), self._a, np.zeros(self._m), np.full(self._m, _INF),
            verbose=False, warm_starting=self._warm_start, polishing=True, polish_refine_iter=5,
            # tight tolerances: ADMM then lands close enough for polishing to find the exact active set, which
            # makes the (rounded) answer independent of the warm start
            eps_abs=1e-8, eps_rel=1e-8, max_iter=20000,
            # rho adapts every 25 iterations, not after a fraction of the (wall-clock) setup time: deterministic
            adaptive_rho=True, adaptive_rho_interval=25,
        )

    def reset(self, road: RoadSpec | None = None) -> None:
        """Start of a run (on `road`, default the same): cold start and forget the last commanded lane, so runs never
        depend on each other. The factorisation is kept."""
        if road is not None:
            self.road = road
        self._solver.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))
        self._last_lane: int | None = None
        self.solves = 0
        self.interventions = 0
        self.lane_holds = 0

    # --- per step ------------------------------------------------------------------------------------------

    def filter(self, obs: Observation, target_lane: int, target_speed_mps: float) -> tuple[int, float, FilterInfo]:
        """The (lane, speed) to command instead of the policy's: unchanged unless safety needs otherwise."""
        road = self.road
        desired = max(0.0, float(target_speed_mps))
        # One lane at a time: a policy that is behind its plan's schedule (its change was held back) may name a lane
        # two over, and the world would steer straight through the one in between
        step_lane = obs.lane + max(-1, min(1, int(target_lane) - obs.lane))
        lane, blocker = self._gate(obs, road, step_lane, desired)
        self._last_lane = lane
        if blocker is not None:
            self.lane_holds += 1
        lanes = set(ego_lanes(obs, road)) | _lanes_between(obs.lane, lane)
        pass_below_mps = self._lane_speed(obs, road, lanes, desired) * self.params.pass_below_share
        leaders = self._leaders(obs, road, lanes, pass_below_mps)
        wanted, holder = self._side_cap(obs, road, lanes, desired, pass_below_mps)
        base = FilterInfo(
            desired_lane=int(target_lane), desired_speed_mps=desired, leaders=len(leaders),
            lane_held=blocker is not None, gate_blocker=blocker, side_holder=holder,
            speed_reduced=wanted < desired - 10 ** -_SPEED_DECIMALS,
        )
        bounds = self._bounds_rhs(leaders) if leaders else None
        if bounds is None or self._keeps_gaps(obs.speed_mps, wanted, bounds):
            speed, info = wanted, base
        else:
            speed, info = self._solve(obs.speed_mps, wanted, bounds, base)
            info = replace(info, desired_speed_mps=desired, speed_reduced=speed < desired - 10 ** -_SPEED_DECIMALS)
        if info.speed_reduced:
            self.interventions += 1
        return lane, speed, info

    def _side(self, b: BSM, obs: Observation, pass_below_mps: float) -> tuple[str, float]:
        """How a vehicle one lane over, ahead by dx and dy to the side (dy < d_safe + margin), is treated, and the
        distance ahead it is kept at: "row" (never draw level: a QP side row), "drop" (the ego is inside that
        distance and clearly behind: it drops back, desired speed capped), or "pass"."""
        p = self.params
        keep = p.d_safe_m + p.margin_m
        dx, dy = b.x_m - obs.x_m, abs(b.y_m - obs.y_m)
        behind_m = math.sqrt(keep**2 - dy**2)
        if dy - (p.ego_width_m + b.width_m) / 2 < p.min_lateral_clearance_m:
            return "row", behind_m  # too close sideways to pass at all
        if p.clearance_shift_m > 0 and dy >= p.d_safe_m + p.lateral_pass_margin_m:
            return "pass", behind_m  # the two have moved apart sideways: level, their centres stay d_safe apart
        if b.speed_mps < pass_below_mps:
            return "pass", behind_m  # staying behind would halve the speed the ego's lane allows: pass it
        if dx >= behind_m:
            return "row", behind_m
        return ("drop" if dx >= p.level_tolerance_m else "pass"), behind_m

    def lateral_offset(self, obs: Observation, lane: int) -> float:
        """Where in its lane the ego should drive [m from the centre, + toward lane + 1]: `clearance_shift_m` away
        from the vehicles one lane over on one side that it is, or within `clearance_lead_s` at their closing speed
        will be, within the Euclidean zone of (level, d_safe + margin centre to centre), if there is room on the side
        it moves to (`_room_toward`); 0 (the centre) while it changes lanes, when there are such vehicles on both
        sides, or when there are none. A shift already begun is held while its vehicle is near (see below)."""
        p = self.params
        road = self.road
        if p.clearance_shift_m <= 0 or lane != obs.lane:
            return 0.0
        keep = p.d_safe_m + p.margin_m
        width = road.lane_width_m
        if width >= keep:
            return 0.0  # lanes this wide keep the zone without moving
        zone_m = math.sqrt(keep**2 - width**2)
        centre = lane_centre_y_m(obs.lane, road)
        now_m = obs.y_m - centre
        away_from = -1 if now_m > 0.1 else 1 if now_m < -0.1 else 0  # the side it has already moved away from
        own = ego_lanes(obs, road, p.ego_width_m)
        sides: set[int] = set()
        for b in obs.neighbours:
            dy = b.y_m - centre
            if abs(dy) >= 1.5 * width or bsm_lanes(b, road) & own:
                continue  # not one lane over (a vehicle overlapping the ego's lane is a leader or a follower)
            side = 1 if dy > 0 else -1
            dx = b.x_m - obs.x_m
            window = zone_m + _closing_mps(obs, b, dx) * p.clearance_lead_s
            if side == away_from:  # already moved away from that side: hold it a little longer
                window += p.clearance_release_m
            if abs(dx) < window:
                sides.add(side)
        room_m = max(0.0, (width - p.ego_width_m) / 2)
        shift_m = min(p.clearance_shift_m, room_m)
        if away_from in sides:
            # Committed: a vehicle on the other side coming near does not pull it back to the centre while it is
            # level with the one it moved away from (that one may be passing on the clearance). Still on its way
            # out it is heading for the lane on that side, and goes on only with room there; without, it stops
            # where it is (back to the centre would close the gap of a pass under way)
            settled = (abs(obs.speed_mps * math.sin(obs.heading_rad)) <= p.clearance_settled_mps
                       and abs(now_m) >= shift_m - 0.1)
            if settled or self._room_toward(obs, road, obs.lane - away_from):
                return -away_from * shift_m
            return round(max(-shift_m, min(shift_m, now_m)), 4)
        if len(sides) != 1:
            return 0.0
        side = sides.pop()
        if not self._room_toward(obs, road, obs.lane - side):
            return 0.0
        return -side * shift_m

    def _room_toward(self, obs: Observation, road: RoadSpec, lane: int) -> bool:
        """Whether the ego may drift toward `lane` (the one beside it on the side it would move to): nobody there
        within d_safe + margin bumper to bumper, or closing to that within `gate_ttc_s`. Moving toward a lane is
        how a lane change begins, so it is done only where one could begin; a shift already made is held."""
        p = self.params
        lane_y_m = lane_centre_y_m(lane, road)
        for b in obs.neighbours:
            # in that lane (its body at its heading overlapping it: a vehicle ending a lane change beyond it still
            # sweeps it), or on its way there: signalling into it, or moving sideways toward it from beyond it
            reach_m = b.width_m / 2 * abs(math.cos(b.heading_rad)) + b.length_m / 2 * abs(math.sin(b.heading_rad))
            overlaps = abs(b.y_m - lane_y_m) < road.lane_width_m / 2 + reach_m
            toward_mps = b.speed_mps * math.sin(b.heading_rad) * (1 if lane_y_m > b.y_m else -1)
            if (not overlaps and lane not in bsm_lanes(b, road) and not signals_into(b, (lane,))
                    and not (toward_mps > p.clearance_settled_mps
                             and abs(b.y_m - lane_y_m) < 2 * road.lane_width_m)):
                continue
            dx = b.x_m - obs.x_m
            bumper_m = abs(dx) - (p.ego_length_m + b.length_m) / 2
            if bumper_m < p.d_safe_m + p.margin_m + _closing_mps(obs, b, dx) * p.gate_ttc_s:
                return False
        return True

    def _lane_speed(self, obs: Observation, road: RoadSpec, lanes: set[int], desired: float) -> float:
        """The speed the ego's own lanes allow: its desired speed, or a slower vehicle ahead in them (or signalling
        into them: it is about to be there) within `pass_lookahead_s` at that speed."""
        reach_m = desired * self.params.pass_lookahead_s
        speed = desired
        for b in obs.neighbours:
            dx = b.x_m - obs.x_m
            if 0 < dx <= reach_m and b.speed_mps < speed and (bsm_lanes(b, road) & lanes or signals_into(b, lanes)):
                speed = max(0.0, b.speed_mps)
        return speed

    def _side_cap(
        self, obs: Observation, road: RoadSpec, lanes: set[int], desired: float, pass_below_mps: float
    ) -> tuple[float, str | None]:
        """The desired speed capped so the ego drops back behind side vehicles it is level with (module doc)."""
        p = self.params
        floor = pass_below_mps  # (half what the lane allows: never dragged below it by a side vehicle)
        cap, holder = desired, None
        for b in obs.neighbours:
            dx = b.x_m - obs.x_m
            if dx <= 0 or bsm_lanes(b, road) & lanes:
                continue
            if dx >= p.level_tolerance_m and signals_into(b, lanes):
                # It wants into the ego's lane: open the bumper gap its change needs (d_safe, plus the progress the
                # change costs it) rather than sit in the side row, where its gate would hold it for good
                need_m = ((p.ego_length_m + b.length_m) / 2 + p.d_safe_m + p.margin_m
                          + lane_change_x_loss_m(b.speed_mps, road.lane_width_m))
                if dx < need_m:
                    bound = max(floor, b.speed_mps - (need_m - dx) / p.courtesy_close_s)
                    if bound < cap:
                        cap, holder = bound, b.vehicle_id
                continue
            if abs(b.y_m - obs.y_m) >= p.d_safe_m + p.margin_m:
                continue
            kind, behind_m = self._side(b, obs, pass_below_mps)
            if kind != "drop":
                continue
            bound = max(floor, b.speed_mps - (behind_m - dx) / p.side_close_s)
            if bound < cap:
                cap, holder = bound, b.vehicle_id
        if holder is None:
            return desired, None
        return max(0.0, round(cap, _SPEED_DECIMALS)), holder

    def _leaders(self, obs: Observation, road: RoadSpec, lanes: set[int], pass_below_mps: float) -> list[_Leader]:
        p = self.params
        keep = p.d_safe_m + p.margin_m
        out = []
        for b in obs.neighbours:
            dx = b.x_m - obs.x_m
            if dx <= 0:
                continue
            if bsm_lanes(b, road) & lanes:
                gap = max(p.d_safe_m, (p.ego_length_m + b.length_m) / 2) + p.margin_m
                out.append(_Leader(b.vehicle_id, dx, max(0.0, b.speed_mps), gap))
                continue
            if abs(b.y_m - obs.y_m) >= keep:
                continue
            kind, behind_m = self._side(b, obs, pass_below_mps)
            if kind == "row":
                out.append(_Leader(b.vehicle_id, dx, max(0.0, b.speed_mps), behind_m, side=True))
        return out

    def _bounds_rhs(self, leaders: list[_Leader]) -> tuple[np.ndarray, float, np.ndarray]:
        """Leader-dependent parts of the gap (k = 1..N), terminal and side rows: max over leaders of D_j - x_j(k)."""
        p = self.params
        # All leaders of a kind at once: per element the same D_j - (dx_j + v_j t_k), and max is exact
        gap, side = np.full(p.horizon, -_INF), np.full(p.horizon, -_INF)
        term = -_INF
        for is_side in (False, True):
            kind = [lead for lead in leaders if lead.side is is_side]
            if not kind:
                continue
            d_m = np.array([lead.gap_m for lead in kind])
            v_mps = np.array([lead.speed_mps for lead in kind])
            x_lead = np.array([lead.dx_m for lead in kind])[:, None] + v_mps[:, None] * self._t_s
            bound = (d_m[:, None] - x_lead).max(axis=0)
            if is_side:
                side = bound
                continue
            gap = bound
            for value in ((d_m - x_lead[:, -1]) - p.terminal_coeff_s * v_mps).tolist():
                term = max(term, value)
        return gap, term, side

    def _keeps_gaps(self, v0: float, desired: float, bounds: tuple[np.ndarray, float, np.ndarray]) -> bool:
        """Whether holding the desired speed (within the acceleration bound) keeps every gap row."""
        p = self.params
        e = math.exp(-p.dt_s / p.speed_tau_s)
        g = p.speed_tau_s * (1 - e)
        v, x = v0, 0.0
        vs, xs = [], []
        for _ in range(p.horizon):
            u = min(max(desired, v - p.speed_tau_s * p.max_decel_mps2), v + p.speed_tau_s * p.max_accel_mps2)
            x = x + u * p.dt_s + (v - u) * g
            v = u + (v - u) * e
            vs.append(v)
            xs.append(x)
        gap, term, side = bounds
        h = p.time_headway_s
        # the rows, element by element, in plain floats: the same arithmetic as on arrays, without their overhead
        for x, v, gap_m, side_m in zip(xs, vs, gap.tolist(), side.tolist(), strict=True):
            if -x - h * v < gap_m - _TOL or -x < side_m - _TOL:
                return False
        return -xs[-1] - (h + p.terminal_coeff_s) * vs[-1] >= term - _TOL

    def _solve(self, v0: float, desired: float, bounds: tuple[np.ndarray, float, np.ndarray],
               base: FilterInfo) -> tuple[float, FilterInfo]:
        p = self.params
        n = p.horizon
        gap, term, side = bounds
        tau = p.speed_tau_s
        lo = np.concatenate([
            gap + self._gap_v0 * v0,
            [term + self._term_v0 * v0],
            side + self._side_v0 * v0,
            -tau * p.max_decel_mps2 + self._acc_v0 * v0,
            # No u >= 0 here: near standstill it would be active together with the gap rows (a degenerate QP that
            # ADMM converges on slowly); a negative answer is clamped to 0 below, which is what the world does.
            np.full(n, -_INF),
            np.zeros(n),
        ])
        hi = np.concatenate([
            np.full(2 * n + 1, _INF),
            tau * p.max_accel_mps2 + self._acc_v0 * v0,
            np.full(n, _INF),
            np.full(n, _INF),
        ])
        q = np.concatenate([np.full(n, -2 * p.w_track * desired), np.full(n, p.w_slack_lin)])
        self._solver.update(q=q, l=lo, u=hi)
        if not self._warm_start:
            self._solver.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))
        started = time.perf_counter()
        result = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - started
        self.solves += 1
        status = str(result.info.status)
        floor = max(0.0, v0 - tau * p.max_decel_mps2)
        if result.info.status_val in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            u0 = float(result.x[0])
            slack = float(max(0.0, np.max(result.x[n:])))
        else:  # cannot happen for this always-feasible QP; if it does, the conservative answer is to brake
            u0, slack = floor, math.inf
        speed = round(min(desired, max(floor, u0, 0.0)), _SPEED_DECIMALS)
        info = FilterInfo(
            desired_lane=base.desired_lane, desired_speed_mps=desired, leaders=base.leaders, active=True,
            speed_reduced=speed < desired - 10 ** -_SPEED_DECIMALS, lane_held=base.lane_held,
            gate_blocker=base.gate_blocker, max_slack_m=round(slack, 6), solver_status=status,
            iterations=int(result.info.iter), solve_time_s=elapsed,
        )
        return speed, info

    def _gate(self, obs: Observation, road: RoadSpec, target_lane: int, desired: float) -> tuple[int, str | None]:
        """The lane to command and, if the change was held back, the vehicle that made it so."""
        last = obs.lane if self._last_lane is None else self._last_lane
        occupied = ego_lanes(obs, road)
        if target_lane == last or target_lane in occupied:
            return target_lane, None  # not the start of a lane change
        p = self.params
        keep = p.d_safe_m + p.gate_margin_m
        steps = max(1, int(round(p.gate_horizon_s / p.dt_s)))
        new_lanes = _lanes_between(obs.lane, target_lane) - set(occupied)
        # the change's curved path costs the ego this much forward progress (most of it within ~1 s): a vehicle
        # behind in the new lane ends up that much closer than constant speeds say
        lag_m = lane_change_x_loss_m(obs.speed_mps, road.lane_width_m)
        # the speed the ego is about to drive at: a follower in the new lane closes on that, not on the speed of now
        # (a vehicle that cuts in while settling behind a slower leader brakes in front of its new follower)
        pace_mps = min(obs.speed_mps, self._lane_speed(obs, road, set(occupied) | new_lanes, desired))
        for b in obs.neighbours:
            if not bsm_lanes(b, road) & new_lanes:
                continue
            dx = b.x_m - obs.x_m
            if dx < 0:
                dx = min(0.0, dx + lag_m)
            dv = b.speed_mps - obs.speed_mps
            # constant speeds over the look-ahead: the closest the two centres come
            closest = _closest_m(dx, dv, p.dt_s, steps)
            if closest < keep:
                return obs.lane, b.vehicle_id
            if dx > 0 and dv < 0 and dx - keep < dv * dv / (2 * p.max_decel_mps2):
                return obs.lane, b.vehicle_id  # ahead, closing, and too close to brake for
            bumper_m = abs(dx) - (p.ego_length_m + b.length_m) / 2
            closing_mps = -dv if dx > 0 else b.speed_mps - pace_mps  # the follower of the two gaining on the leader
            # (with the same model-error margin as the lateral rule: the change's path and the others' speeds are
            # estimates, and a gap started at exactly d_safe ended under it)
            if bumper_m < p.d_safe_m + p.gate_margin_m + max(0.0, closing_mps) * p.gate_ttc_s:
                return obs.lane, b.vehicle_id  # the new lane's gap is, or within gate_ttc_s would be, under d_safe
        beside = self._beside_after_change(obs, road, target_lane, keep)
        if beside is not None:
            return obs.lane, beside
        return target_lane, None

    def _beside_after_change(self, obs: Observation, road: RoadSpec, target_lane: int, keep_m: float) -> str | None:
        """A vehicle in the lane beyond the new one that the change would bring within `keep_m` (centre to centre),
        constant speeds over the change: entering the lane next to it level is what the side rule never lets a
        vehicle already there do, and the ego would arrive level, too late for that rule to drop it back."""
        p = self.params
        step = 1 if target_lane > obs.lane else -1
        beyond = target_lane + step
        if not valid_lane(beyond, road):
            return None
        dy_after_m = abs(lane_centre_y_m(beyond, road) - lane_centre_y_m(target_lane, road))
        if dy_after_m >= keep_m:
            return None
        zone_m = math.sqrt(keep_m**2 - dy_after_m**2)
        steps = max(1, int(round(LANE_CHANGE_S / p.dt_s)))
        for b in obs.neighbours:
            if beyond not in bsm_lanes(b, road):
                continue
            dx = b.x_m - obs.x_m
            dv = b.speed_mps - obs.speed_mps
            if _closest_m(dx, dv, p.dt_s, steps) < zone_m:
                return b.vehicle_id
        return None


def _closing_mps(obs: Observation, b: BSM, dx_m: float) -> float:
    """How fast the ego and `b`, `dx_m` ahead of it (behind when negative), close in on each other (0 if not)."""
    return max(0.0, obs.speed_mps - b.speed_mps if dx_m > 0 else b.speed_mps - obs.speed_mps)


def _closest_m(dx_m: float, dv_mps: float, dt_s: float, steps: int) -> float:
    """The closest two centres `dx_m` apart, closing at `-dv_mps`, come over `steps` steps at constant speeds."""
    return min(abs(dx_m + dv_mps * dt_s * k) for k in range(steps + 1))


def _lanes_between(a: int, b: int) -> set[int]:
    lo, hi = min(a, b), max(a, b)
    return set(range(lo, hi + 1))
