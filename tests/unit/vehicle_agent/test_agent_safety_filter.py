"""Safety filter: unchanged when free, keeps gaps in a closed loop with the conductor's speed controller, always
answers (slack), warm start = cold start, deterministic, and the lateral gate."""

from __future__ import annotations

import math

import pytest
from mindcavs_proto import BSM
from vehicle_agent.domain.lanes import turn_signal
from vehicle_agent.domain.safety_filter import DEFAULT_FILTER, SafetyFilter

CRUISE = 40 / 3.6
TAU_S = 0.6  # the conductor's speed controller: a = (v_target - v) / 0.6 s, bounded to ±6 m/s^2
A_MAX = 6.0
KEEP_M = DEFAULT_FILTER.d_safe_m + DEFAULT_FILTER.margin_m


class _Car:
    """Point mass driven like the conductor drives a vehicle: 2 substeps of 0.05 s, P speed control, lateral ramp."""

    def __init__(self, vehicle_id: str, x_m: float, lane: int, speed_mps: float) -> None:
        self.vehicle_id, self.x_m, self.y_m, self.speed_mps = vehicle_id, x_m, (lane - 1) * 4.0, speed_mps
        self.target_lane, self.target_speed_mps = lane, speed_mps
        self.max_abs_accel = 0.0
        self.turn_signal = 0

    @property
    def lane(self) -> int:
        return int(round(self.y_m / 4.0)) + 1

    def bsm(self, step: int) -> BSM:
        return BSM(
            vehicle_id=self.vehicle_id, step=step, sim_time_s=round(step * 0.1, 6), x_m=self.x_m, y_m=self.y_m,
            speed_mps=self.speed_mps, heading_rad=0.0, lane=self.lane, turn_signal=self.turn_signal,
        )

    def advance(self) -> None:
        for _ in range(2):
            accel = max(-A_MAX, min(A_MAX, (self.target_speed_mps - self.speed_mps) / TAU_S))
            self.max_abs_accel = max(self.max_abs_accel, abs(accel))
            self.x_m += self.speed_mps * 0.05
            self.speed_mps = max(0.0, self.speed_mps + accel * 0.05)
            dy = (self.target_lane - 1) * 4.0 - self.y_m
            self.y_m += max(-0.1, min(0.1, dy))  # 2 m/s lateral


def _obs(mk, ego: _Car, others: list[_Car], step: int = 0):
    return mk.obs(ego.vehicle_id, [ego.bsm(step)] + [o.bsm(step) for o in others], step=step)


def _follow(mk, flt: SafetyFilter, ego: _Car, leader: _Car, desired_mps: float, steps: int, leader_speed=None):
    """Closed loop: the ego asks for `desired_mps`, the filter answers, both cars advance. Returns min centre gap
    and the commands."""
    min_gap, commands = math.inf, []
    for step in range(steps):
        if leader_speed is not None:
            leader.target_speed_mps = leader_speed(step)
        lane, speed, info = flt.filter(_obs(mk, ego, [leader], step), ego.target_lane, desired_mps)
        assert speed <= desired_mps + 1e-9  # the filter only ever slows down
        commands.append((lane, speed))
        ego.target_lane, ego.target_speed_mps = lane, speed
        ego.advance()
        leader.advance()
        min_gap = min(min_gap, math.hypot(leader.x_m - ego.x_m, leader.y_m - ego.y_m))
    return min_gap, commands


def test_no_vehicle_leaves_lane_and_speed_unchanged(mk):
    flt = SafetyFilter(mk.road4)
    for desired in (0.0, 5.0, CRUISE, 13.8889, 30.0):
        lane, speed, info = flt.filter(_obs(mk, _Car("E", 100.0, 2, CRUISE), []), 3, desired)
        assert (lane, speed) == (3, desired)
        assert not info.active and not info.speed_reduced and not info.lane_held
    assert flt.solves == 0


def test_a_leader_far_enough_ahead_changes_nothing(mk):
    flt = SafetyFilter(mk.road4)
    lane, speed, info = flt.filter(_obs(mk, _Car("E", 100.0, 2, CRUISE), [_Car("L", 140.0, 2, CRUISE)]), 2, 13.8889)
    assert (lane, speed) == (2, 13.8889) and info.leaders == 1 and not info.active


def test_leader_closing_fast_reduces_the_target_speed_and_the_gap_is_kept(mk):
    flt = SafetyFilter(mk.road4)
    ego, leader = _Car("E", 0.0, 1, 13.8889), _Car("L", 40.0, 1, 3.0)
    first_lane, first_speed, info = flt.filter(_obs(mk, ego, [leader]), 1, 13.8889)
    min_gap, commands = _follow(mk, flt, ego, leader, 13.8889, steps=200)
    assert min_gap >= KEEP_M - 0.05
    assert ego.max_abs_accel <= A_MAX + 1e-9
    assert min(s for _, s in commands) < 13.8889 - 5.0  # it did slow down a lot
    # settles behind the leader at its speed with the headway: D + h v
    assert leader.x_m - ego.x_m == pytest.approx(KEEP_M + DEFAULT_FILTER.time_headway_s * 3.0, abs=0.05)
    assert ego.speed_mps == pytest.approx(3.0, abs=0.01)


def test_a_braking_leader_is_followed_without_violating_the_gap(mk):
    flt = SafetyFilter(mk.road4)
    ego, leader = _Car("E", 0.0, 1, CRUISE), _Car("L", 20.0, 1, CRUISE)
    min_gap, _ = _follow(mk, flt, ego, leader, CRUISE, steps=150, leader_speed=lambda k: 0.0 if k >= 10 else CRUISE)
    # The leader is predicted at constant speed, so its full braking eats a little of the 1 m margin, never d_safe
    assert min_gap >= DEFAULT_FILTER.d_safe_m + 0.5
    assert leader.speed_mps == pytest.approx(0.0, abs=1e-6) and ego.speed_mps == pytest.approx(0.0, abs=0.01)


def test_commanded_acceleration_stays_within_the_bound(mk):
    flt = SafetyFilter(mk.road4)
    ego, leader = _Car("E", 0.0, 1, 13.8889), _Car("L", 30.0, 1, 2.0)
    for step in range(60):
        _, speed, _ = flt.filter(_obs(mk, ego, [leader], step), 1, 13.8889)
        assert (speed - ego.speed_mps) / TAU_S >= -A_MAX - 1e-6
        ego.target_speed_mps = speed
        ego.advance()
        leader.advance()


def test_infeasible_case_still_answers_and_brakes_maximally(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 2, CRUISE)
    lane, speed, info = flt.filter(_obs(mk, ego, [_Car("L", 104.5, 2, CRUISE)]), 2, CRUISE)
    assert info.active and info.solver_status == "solved"
    assert info.max_slack_m > 0.0  # the gap cannot be kept: the slack says by how much
    assert lane == 2
    assert speed == pytest.approx(CRUISE - TAU_S * A_MAX, abs=1e-3)  # a = -6 m/s^2


def test_warm_start_gives_the_same_answers_as_cold_start(mk):
    def run(warm: bool):
        flt = SafetyFilter(mk.road4, warm_start=warm)
        ego, leader = _Car("E", 0.0, 1, 13.8889), _Car("L", 35.0, 1, 4.0)
        return _follow(mk, flt, ego, leader, 13.8889, steps=120, leader_speed=lambda k: 8.0 if k > 60 else 4.0)[1]

    warm, cold = run(True), run(False)
    assert warm == cold
    assert len(set(warm)) > 10  # the QP was really in charge of many steps


def test_same_inputs_same_outputs_and_reset_forgets_the_previous_run(mk):
    def run(flt: SafetyFilter):
        ego, leader = _Car("E", 0.0, 1, 13.8889), _Car("L", 35.0, 1, 4.0)
        return _follow(mk, flt, ego, leader, 13.8889, steps=80)[1]

    used = SafetyFilter(mk.road4)
    first = run(used)
    used.reset()
    assert run(used) == first == run(SafetyFilter(mk.road4))


def test_a_vehicle_in_the_target_lane_counts_during_a_lane_change(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, 13.8889)
    slow_in_lane_2 = _Car("L", 130.0, 2, 5.0)  # far enough for the gate to let the change start (25 m bumper gap)
    _, keep_speed, keep_info = flt.filter(_obs(mk, ego, [slow_in_lane_2]), 1, 13.8889)
    assert keep_speed == 13.8889 and not keep_info.active  # the next lane is not the ego's business
    flt.reset()
    lane, speed, info = flt.filter(_obs(mk, ego, [slow_in_lane_2]), 2, 13.8889)
    assert lane == 2 and speed < 13.8889 - 0.5 and info.active


def test_while_straddling_both_lanes_are_watched(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, 13.8889)
    ego.y_m = 2.0  # half way between Lane 1 and Lane 2, steering back to Lane 1
    _, speed, info = flt.filter(_obs(mk, ego, [_Car("L", 120.0, 2, 5.0)]), 1, 13.8889)
    assert info.active and speed < 13.8889 - 0.5


def test_a_vehicle_in_the_next_lane_at_about_the_ego_speed_is_not_passed(mk):
    # 4 m lanes, 5 m Euclidean d_safe: drawing level with a car one lane over counts as a violation, and passing one
    # that is barely slower would stay level for seconds: the ego settles behind it instead
    flt = SafetyFilter(mk.road4)
    ego, beside = _Car("E", 0.0, 1, CRUISE), _Car("N", 12.0, 2, CRUISE - 1.0)
    min_gap, _ = _follow(mk, flt, ego, beside, CRUISE, steps=300)
    assert min_gap >= DEFAULT_FILTER.d_safe_m
    assert ego.x_m < beside.x_m
    assert ego.speed_mps == pytest.approx(CRUISE - 1.0, abs=0.05)  # following it, 1 m/s below what it wants
    far = _Car("F", 12.0, 3, CRUISE - 2.0)  # two lanes over (8 m): passing it is fine
    flt.reset()
    _, speed, info = flt.filter(_obs(mk, _Car("E", 0.0, 1, 13.8889), [far]), 1, 13.8889)
    assert speed == 13.8889 and info.leaders == 0 and info.side_holder is None


def test_a_much_slower_vehicle_in_the_next_lane_is_passed_on_lateral_clearance(mk):
    # A neighbour one lane over that has slowed to 3 m/s (its plan, its leader): the ego does not slow down with it
    flt = SafetyFilter(mk.road4)
    ego, beside = _Car("E", 0.0, 1, CRUISE), _Car("N", 12.0, 2, 3.0)
    _, commands = _follow(mk, flt, ego, beside, CRUISE, steps=100)
    assert ego.x_m > beside.x_m + 10.0  # passed
    assert min(speed for _, speed in commands) > CRUISE * DEFAULT_FILTER.pass_below_share - 1e-6


def test_a_slow_neighbour_is_not_passed_when_the_ego_lane_is_as_slow(mk):
    # A jam in every lane: the neighbour one lane over crawls at 3 m/s 4.2 m ahead, and so does the ego's own
    # leader 25 m ahead. Passing the neighbour would gain nothing and crawl level with it (a Euclidean violation)
    # for seconds: the ego stays behind it, as it does where the neighbour is not much slower than its lane.
    flt = SafetyFilter(mk.road4)
    ego, beside, ahead = _Car("E", 0.0, 1, 3.0), _Car("N", 4.2, 2, 3.0), _Car("A", 25.0, 1, 3.0)
    for step in range(100):
        obs = _obs(mk, ego, [beside, ahead], step)
        _, speed, _ = flt.filter(obs, 1, CRUISE)
        ego.target_speed_mps = speed
        for car in (ego, beside, ahead):
            car.advance()
        assert math.hypot(beside.x_m - ego.x_m, beside.y_m - ego.y_m) >= DEFAULT_FILTER.d_safe_m
    assert ego.x_m < beside.x_m
    # with its own lane free it passes the same neighbour (the rule above, unchanged) ...
    flt.reset()
    _, speed, info = flt.filter(_obs(mk, _Car("E", 0.0, 1, 3.0), [_Car("N", 4.2, 2, 3.0)]), 1, CRUISE)
    assert speed == CRUISE and info.side_holder is None
    # ... but not while a slow vehicle ahead signals into the ego's lane: it is about to be the ego's leader
    merging = _Car("M", 20.0, 2, 3.0)
    merging.turn_signal = -1
    flt.reset()
    _, speed, info = flt.filter(_obs(mk, _Car("E", 0.0, 1, 3.0), [_Car("N", 4.2, 2, 3.0), merging]), 1, CRUISE)
    assert speed < 3.0 and info.side_holder == "N"


def test_a_neighbour_drifting_toward_the_ego_lane_is_still_not_passed(mk):
    # 2.8 m sideways: 0.8 m between the bodies, less than the clearance passing needs
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 0.0, 1, CRUISE)
    drifting = _Car("N", 3.0, 2, 3.0)
    drifting.y_m = 2.8
    _, speed, info = flt.filter(_obs(mk, ego, [drifting]), 1, CRUISE)
    assert info.active and speed < CRUISE - 1.0


def _merge_beside_a_follower(mk, signals: bool, steps: int = 100) -> tuple[int | None, float]:
    """N (lane 2, 5 m ahead, same speed) wants into lane 1 where E cruises; both through their own filter.

    Returns the step at which N's change was let go (None: held throughout) and the least centre distance."""
    flt_e, flt_n = SafetyFilter(mk.road4), SafetyFilter(mk.road4)
    ego, merger = _Car("E", 0.0, 1, CRUISE), _Car("N", 5.0, 2, CRUISE)
    released, min_gap = None, math.inf
    for step in range(steps):
        merger.turn_signal = turn_signal(merger.lane, 1) if signals else 0
        lane_e, speed_e, _ = flt_e.filter(_obs(mk, ego, [merger], step), 1, CRUISE)
        lane_n, speed_n, _ = flt_n.filter(_obs(mk, merger, [ego], step), 1, CRUISE)
        if lane_n == 1 and released is None:
            released = step
        ego.target_lane, ego.target_speed_mps = lane_e, speed_e
        merger.target_lane, merger.target_speed_mps = lane_n, speed_n
        ego.advance()
        merger.advance()
        min_gap = min(min_gap, math.hypot(merger.x_m - ego.x_m, merger.y_m - ego.y_m))
    return released, min_gap


def test_a_follower_one_lane_over_drops_back_for_a_vehicle_that_signals_into_its_lane(mk):
    # Without a signal E keeps its side row 4-5 m behind N, inside N's gate, for good: N's change is held
    # throughout (the box seen in dense traffic). With N signalling, E opens the gap and N goes within seconds.
    held, _ = _merge_beside_a_follower(mk, signals=False)
    assert held is None
    released, min_gap = _merge_beside_a_follower(mk, signals=True)
    # within the time a plan gives it: signalled SIGNAL_LEAD_S (3 s) ahead, abandoned 1 s after it was due
    assert released is not None and released * 0.1 <= 4.0
    assert min_gap >= DEFAULT_FILTER.d_safe_m - 0.5  # level one lane over is not reached either


def test_a_signal_into_another_lane_or_from_a_vehicle_behind_changes_nothing(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 0.0, 1, CRUISE)
    for other in (_Car("A", 5.0, 3, CRUISE), _Car("B", -5.0, 2, CRUISE)):
        other.turn_signal = -1  # A: from lane 3 into lane 2; B: into lane 1, but behind the ego
        _, speed, info = flt.filter(_obs(mk, ego, [other]), 1, CRUISE)
        assert speed == CRUISE and info.side_holder is None


def _two_level(mk, dx_m: float, steps: int = 150):
    """Two cars level-ish in Lanes 1 and 2, each filtered, each seeing the other `dx_m` ahead (perception noise
    around dx = 0 does exactly that); returns their speed histories."""
    filters = {"A": SafetyFilter(mk.road4), "B": SafetyFilter(mk.road4)}
    cars = {"A": _Car("A", 0.0, 1, CRUISE), "B": _Car("B", 0.0, 2, CRUISE)}
    speeds = {"A": [], "B": []}
    for step in range(steps):
        for vid, car in cars.items():
            other = cars["B" if vid == "A" else "A"]
            seen = _Car(other.vehicle_id, car.x_m + dx_m, other.lane, other.speed_mps)
            _, speed, _ = filters[vid].filter(_obs(mk, car, [seen], step), car.lane, CRUISE)
            car.target_speed_mps = speed
        for vid, car in cars.items():
            car.advance()
            speeds[vid].append(car.speed_mps)
    return speeds


@pytest.mark.parametrize("dx_m", [0.3, 2.5])
def test_two_vehicles_side_by_side_do_not_brake_each_other_to_a_standstill(mk, dx_m):
    # Each sees the other ahead in the next lane (noise around level, or 2.5 m: the collapse's 4.7 m centre distance).
    # The old "never pass" rule braked both as hard as it could, at the same rate, so they stayed level down to 0.
    speeds = _two_level(mk, dx_m)
    for vid in ("A", "B"):
        assert min(speeds[vid]) >= CRUISE * DEFAULT_FILTER.pass_below_share - 1e-3, vid

def test_gate_holds_the_lane_when_the_target_lane_is_occupied_alongside(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    lane, speed, info = flt.filter(_obs(mk, ego, [_Car("N", 102.0, 2, CRUISE)]), 2, CRUISE)
    assert lane == 1 and info.lane_held and info.gate_blocker == "N" and info.desired_lane == 2
    assert flt.lane_holds == 1


def test_gate_holds_the_lane_for_a_fast_vehicle_closing_from_behind(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("R", 90.0, 2, CRUISE + 6.0)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "R"
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("R", 88.5, 2, CRUISE)]), 2, CRUISE)
    # 11.5 m behind at equal speed: no immediate collision, and 5.8 m bumper to bumper after the change's 0.7 m
    # loss of progress (10 m would leave 4.3 m, a lane-aware conflict)
    assert lane == 2 and not info.lane_held
    # 11 m leaves 5.3 m: over d_safe, but within the gate's model-error margin (a change started there ended at
    # 4.9 m in generated traffic)
    flt.reset()
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("R", 89.0, 2, CRUISE)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "R"


def test_gate_counts_a_follower_closing_on_the_speed_the_ego_is_about_to_slow_to(mk):
    # 12 m ahead of a follower in the new lane at its speed: 5.9 m bumper to bumper after the change's 1.1 m loss,
    # clear at the speeds of now. But the new lane's leader, 15 m further on at 6 m/s, is what the ego will follow:
    # it brakes 1.2 m/s in front of the follower, which closes on it (in generated traffic such a cut-in ended 4.7 m
    # bumper to bumper)
    ego, follower = _Car("E", 100.0, 2, 7.2), _Car("R", 88.0, 3, 7.2)
    lane, _, info = SafetyFilter(mk.road4).filter(_obs(mk, ego, [follower]), 3, 9.1)
    assert lane == 3 and not info.lane_held
    lane, _, info = SafetyFilter(mk.road4).filter(_obs(mk, ego, [follower, _Car("L", 115.0, 3, 6.0)]), 3, 9.1)
    assert lane == 2 and info.gate_blocker == "R"
    # a plan that itself slows the ego counts the same way
    lane, _, info = SafetyFilter(mk.road4).filter(_obs(mk, ego, [follower]), 3, 6.0)
    assert lane == 2 and info.gate_blocker == "R"


def test_gate_holds_a_cut_in_that_would_leave_less_than_d_safe_bumper_to_bumper(mk):
    # 8 m centre to centre is clear of the Euclidean 5.5 m, but a 3 m bumper gap in one lane is a lane-aware conflict
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("R", 92.0, 2, CRUISE)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "R"
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("A", 108.0, 2, CRUISE)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "A"


def test_gate_holds_a_change_behind_a_slower_vehicle_reached_in_under_the_gate_ttc(mk):
    # 10 m bumper gap closing at 6 m/s: 1.7 s to collision, although braking for it would still be possible
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("S", 115.0, 2, CRUISE - 6.0)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "S"
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("S", 125.0, 2, CRUISE - 6.0)]), 2, CRUISE)
    assert lane == 2 and not info.lane_held  # 20 m: 3.3 s to close, time to settle behind it


def test_gate_counts_the_progress_a_change_costs_against_a_vehicle_behind_in_the_new_lane(mk):
    # 10.4 m centre to centre (bumper 5.4 m) to a follower in the new lane at the same speed: clear at constant
    # speeds, but the curved path leaves the ego ~0.65 m behind a straight one at 11.8 m/s (7.7 / v, measured in
    # the world): 4.75 m bumper to bumper once across, under d_safe
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 3, 11.8)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("F", 89.6, 2, 11.8)]), 2, 11.8)
    assert lane == 3 and info.gate_blocker == "F"
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("F", 88.4, 2, 11.8)]), 2, 11.8)
    assert lane == 2 and not info.lane_held  # 1.2 m more: 5.95 m after the loss, beyond d_safe + the 0.5 m margin


def test_gate_holds_a_change_that_would_arrive_level_with_a_vehicle_in_the_lane_beyond(mk):
    # Lane 1 -> 2 with a vehicle in lane 3 1.6 m ahead at the same speed: 8 m apart sideways now, 4 m once in
    # lane 2 (3 m centre to centre, inside d_safe 5 m): the side rule of a vehicle already there never lets it
    # draw level, so the change must not make it arrive level
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("B", 101.6, 3, CRUISE)]), 2, CRUISE)
    assert lane == 1 and info.gate_blocker == "B"
    # one that the change leaves clear of the zone (sqrt(5.5^2 - 4^2) = 3.8 m) at constant speeds is no reason
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("B", 110.0, 3, CRUISE)]), 2, CRUISE)
    assert lane == 2 and not info.lane_held
    # the same from the other side (4 -> 3, a vehicle in lane 2 behind, closing into the zone within the change)
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 4, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("C", 92.0, 2, CRUISE + 3.0)]), 3, CRUISE)
    assert lane == 4 and info.gate_blocker == "C"


def test_gate_holds_the_lane_for_a_stopped_vehicle_ahead_that_cannot_be_braked_for(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, 13.8889)
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("S", 115.0, 2, 0.0)]), 2, 13.8889)
    assert lane == 1 and info.gate_blocker == "S"


def test_gate_only_guards_the_start_of_a_change(mk):
    flt = SafetyFilter(mk.road4)
    ego = _Car("E", 100.0, 1, CRUISE)
    assert flt.filter(_obs(mk, ego, [_Car("N", 130.0, 2, CRUISE)]), 2, CRUISE)[0] == 2  # started: clear
    # one step later someone is alongside: the change is under way, the gate does not yank it back
    lane, _, info = flt.filter(_obs(mk, ego, [_Car("N", 101.0, 2, CRUISE)], step=1), 2, CRUISE)
    assert lane == 2 and not info.lane_held


def test_a_lane_two_over_is_approached_one_lane_at_a_time_and_the_one_between_is_checked(mk):
    # A plan whose change was held back runs on to its next primitive (Lane 3) while the ego is still in Lane 1, with
    # a car 5 m behind in Lane 2: steering for Lane 3 at once would cut through Lane 2 in front of it (a crash in
    # the collapse run). The filter names Lane 2 first, and the gate holds it.
    flt = SafetyFilter(mk.road4)
    ego, behind = _Car("E", 100.0, 1, CRUISE), _Car("B", 95.0, 2, CRUISE)
    lane, _, info = flt.filter(_obs(mk, ego, [behind]), 3, CRUISE)
    assert lane == 1 and info.lane_held and info.gate_blocker == "B"
    flt.reset()
    lane, _, info = flt.filter(_obs(mk, ego, []), 3, CRUISE)
    assert lane == 2 and not info.lane_held
