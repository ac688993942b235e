"""Closed-loop checks on a tiny kinematic world: IA and MIND reach their goals in S1-S3 without gap violations.

Commands pass through the safety filter as in the node (`filtered=False` runs the bare policies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
from mindcavs_proto import BSM, AckDecision, IntentRequest, ScenarioSpec, ValidatorVerdict, load_scenario
from vehicle_agent.domain.ia import IsolatedAutonomyPolicy
from vehicle_agent.domain.mind import MindAgent
from vehicle_agent.domain.perception import observe
from vehicle_agent.domain.planner import PLAN_HOLD_LOOKAHEAD_S, goal_lane
from vehicle_agent.domain.safety_filter import SafetyFilter

DT_S = 0.1
LATERAL_SPEED_MPS = 2.0  # one 4 m lane in 2 s: about the conductor's measured settle time
SPEED_GAIN_PER_S = 1 / 0.6  # highway-env's speed controller gain, bounded to ±6 m/s^2 like the conductor


@dataclass
class _Car:
    vehicle_id: str
    x_m: float
    y_m: float
    speed_mps: float
    target_lane: int
    target_speed_mps: float


class KinematicWorld:
    """Point-mass cars: speed tracks its target at bounded acceleration, y moves toward the target lane's centre.

    Like the conductor, the exit lane can only be steered into beside the exit's extent (past it, a car already
    in the exit lane simply drives on).
    """

    def __init__(self, scenario: ScenarioSpec) -> None:
        self.scenario = scenario
        self.road = scenario.road
        w = self.road.lane_width_m
        self.cars = {
            v.vehicle_id: _Car(v.vehicle_id, v.x_m, (v.lane - 1) * w, v.speed_mps, v.lane, v.speed_mps)
            for v in scenario.vehicles
        }
        self.step = 0
        self.min_distance_m = math.inf
        self.lane_history: dict[str, list[int]] = {vid: [] for vid in self.cars}
        self.y_history: dict[str, list[float]] = {vid: [] for vid in self.cars}
        self.speed_history: dict[str, list[float]] = {vid: [] for vid in self.cars}
        self.exit_entry_x_m: dict[str, float] = {}

    def lane_of(self, car: _Car) -> int:
        return int(round(car.y_m / self.road.lane_width_m)) + 1

    def bsms(self) -> list[BSM]:
        t = round(self.step * DT_S, 6)
        return [
            BSM(
                vehicle_id=c.vehicle_id,
                step=self.step,
                sim_time_s=t,
                x_m=c.x_m,
                y_m=c.y_m,
                speed_mps=c.speed_mps,
                heading_rad=0.0,
                lane=self.lane_of(c),
            )
            for c in self.cars.values()
        ]

    def apply(self, vehicle_id: str, target_lane: int, target_speed_mps: float) -> None:
        car = self.cars[vehicle_id]
        exit_ = self.road.exit
        if target_lane > self.road.lanes_count and self.lane_of(car) <= self.road.lanes_count:
            beside = exit_ is not None and exit_.start_x_m <= car.x_m <= exit_.start_x_m + exit_.length_m
            if not beside:
                target_lane = self.road.lanes_count
            elif vehicle_id not in self.exit_entry_x_m:
                self.exit_entry_x_m[vehicle_id] = car.x_m
        car.target_lane, car.target_speed_mps = target_lane, target_speed_mps

    def advance(self) -> None:
        for car in self.cars.values():
            accel = max(-6.0, min(6.0, (car.target_speed_mps - car.speed_mps) * SPEED_GAIN_PER_S))
            car.speed_mps = max(0.0, car.speed_mps + accel * DT_S)
            car.x_m += car.speed_mps * DT_S
            dy = (car.target_lane - 1) * self.road.lane_width_m - car.y_m
            car.y_m += max(-LATERAL_SPEED_MPS * DT_S, min(LATERAL_SPEED_MPS * DT_S, dy))
        cars = list(self.cars.values())
        for i, a in enumerate(cars):
            for b in cars[i + 1 :]:
                self.min_distance_m = min(self.min_distance_m, math.hypot(a.x_m - b.x_m, a.y_m - b.y_m))
        for car in cars:
            self.lane_history[car.vehicle_id].append(self.lane_of(car))
            self.y_history[car.vehicle_id].append(car.y_m)
            self.speed_history[car.vehicle_id].append(car.speed_mps)
        self.step += 1


def _goal_reached_s(world: KinematicWorld, vehicle_id: str) -> float | None:
    lane = goal_lane(world.scenario.vehicle(vehicle_id).goal, world.road)
    history = world.lane_history[vehicle_id]
    return next(((k + 1) * DT_S for k, seen in enumerate(history) if seen == lane), None)


def _run_ia(name: str, steps: int = 600, filtered: bool = True) -> KinematicWorld:
    world = KinematicWorld(load_scenario(name))
    policies = {v.vehicle_id: IsolatedAutonomyPolicy(v.vehicle_id, v.goal, world.road) for v in world.scenario.vehicles}
    filters = {vid: SafetyFilter(world.road) for vid in policies}
    for _ in range(steps):
        bsms = world.bsms()
        for vid, policy in policies.items():
            obs = observe(vid, bsms, world.road, world.step, world.step * DT_S)
            lane, speed = policy.act(obs)
            if filtered:
                lane, speed, _ = filters[vid].filter(obs, lane, speed)
            world.apply(vid, lane, speed)
        world.advance()
    return world


class _AckingArbiter:
    """Approves every plan as proposed, decided at k + 1 and effective after a modelled 335 ms (paper §V-D)."""

    def __init__(self, latency_s: float = 0.335, reply: bool = True) -> None:
        self.latency_s = latency_s
        self.reply = reply
        self.requests: list[IntentRequest] = []

    def decide(self, request: IntentRequest) -> AckDecision:
        decided = request.step + 1
        return AckDecision(
            request_id=request.request_id,
            run_id=request.run_id,
            vehicle_id=request.vehicle_id,
            mec_id="mec",
            decided_step=decided,
            effective_step=decided + round(self.latency_s / DT_S),
            modelled_latency_s=self.latency_s,
            rationale="ok",
            reasoner="test",
            verdict=ValidatorVerdict(ok=True),
            approved_plan=request.plan,
        )


def _with_room(name: str) -> ScenarioSpec:
    """The scenario with V2 10 m further back (16 m behind V1, an 11 m bumper gap). An approve-everything arbiter
    sends V1 into V2's lane at once; from the paper's start (6 m ahead, a 1 m bumper gap) the lateral gate holds
    such a cut-in back, as it must (the real arbiter revises it: it speeds V1 up first)."""
    spec = load_scenario(name)
    vehicles = [v.model_copy(update={"x_m": v.x_m - 10.0}) if v.vehicle_id == "V2" else v for v in spec.vehicles]
    return spec.model_copy(update={"vehicles": vehicles})


def _run_mind(
    name: str | ScenarioSpec, arbiter: _AckingArbiter, steps: int = 600, filtered: bool = True
) -> tuple[KinematicWorld, dict[str, MindAgent]]:
    world = KinematicWorld(load_scenario(name) if isinstance(name, str) else name)
    filters = {v.vehicle_id: SafetyFilter(world.road) for v in world.scenario.vehicles}
    agents = {}
    for v in world.scenario.vehicles:
        agents[v.vehicle_id] = MindAgent(v.vehicle_id, v.goal, world.road, DT_S, priority_class=v.priority_class)
        agents[v.vehicle_id].reset("run")
    in_flight: dict[str, IntentRequest] = {}
    for _ in range(steps):
        bsms = world.bsms()
        for vid, agent in agents.items():
            # what the node does: a due reply is delivered (or timed out) before the control is computed
            due = agent.pending_request_needing_reply(world.step)
            if due is not None:
                if arbiter.reply:
                    agent.on_decision(arbiter.decide(in_flight.pop(due)))
                else:
                    agent.on_reply_timeout(due)
            obs = observe(vid, bsms, world.road, world.step, world.step * DT_S)
            out = agent.on_tick(obs, world.step, world.step * DT_S)
            if out.request is not None:
                arbiter.requests.append(out.request)
                in_flight[out.request.request_id] = out.request
            lane, speed = out.target_lane, out.target_speed_mps
            if filtered:
                lane, speed, _ = filters[vid].filter(obs, lane, speed)
            world.apply(vid, lane, speed)
        world.advance()
    return world, agents


@pytest.mark.parametrize("name", ["S1", "S2", "S3"])
def test_ia_reaches_every_goal_without_gap_violations(name):
    world = _run_ia(name)
    for vid in world.scenario.target_vehicle_ids:
        reached = _goal_reached_s(world, vid)
        assert reached is not None and reached < 40.0, (vid, reached)
    assert world.min_distance_m >= 5.0


def test_ia_s2_does_not_deadlock():
    world = _run_ia("S2", steps=300)
    assert _goal_reached_s(world, "V1") is not None
    assert _goal_reached_s(world, "V2") is not None


def test_ia_s3_enters_the_exit_lane_beside_the_exit():
    world = _run_ia("S3")
    exit_ = world.road.exit
    assert exit_.start_x_m <= world.exit_entry_x_m["V1"] <= exit_.start_x_m + exit_.length_m
    assert world.lane_history["V1"][-1] == world.road.exit_lane


def test_ia_keeps_the_keep_lane_vehicle_in_its_lane():
    world = _run_ia("S1")
    assert set(world.lane_history["V2"]) == {2}


@pytest.mark.parametrize("name", ["S1", "S3"])
def test_mind_with_an_approving_arbiter_reaches_the_goal(name):
    arbiter = _AckingArbiter()
    world, agents = _run_mind(_with_room(name), arbiter)
    reached = _goal_reached_s(world, "V1")
    assert reached is not None and reached < 40.0
    assert world.min_distance_m >= 5.0
    assert agents["V1"].counters.fallbacks == 0
    plans = [r.plan for r in arbiter.requests]
    if name == "S1":
        assert len(plans) == 1  # one multi-lane plan covers the whole manoeuvre
    else:
        # the exit is far: the rightmost lane is reached in one plan, the wait beside it in stages, the last
        # stage takes the exit; no stage commits to a longer hold than the planner's lookahead
        assert len(plans) >= 2
        assert all(p.primitives[-1].target_lane == world.road.lanes_count for p in plans[:-1])
        assert plans[-1].primitives[-1].target_lane == world.road.exit_lane
        assert max(p.hold_s for plan in plans for p in plan.primitives) <= PLAN_HOLD_LOOKAHEAD_S
    assert agents["V1"].counters.horizon_overruns == 0
    assert agents["V2"].counters.requests == 0  # keep lane: nothing to ask


def test_mind_does_not_move_before_approval_takes_effect():
    arbiter = _AckingArbiter(latency_s=0.69)
    world, _ = _run_mind(_with_room("S1"), arbiter, steps=120)
    effective = arbiter.requests[0].step + 1 + round(0.69 / DT_S)
    assert arbiter.requests[0].plan.primitives[0].target_lane == 2  # direct: the change is the first primitive
    # y_history[k] is the lateral position after advance k: the control of step `effective` is the first to steer
    assert all(y == 0.0 for y in world.y_history["V1"][:effective])
    assert world.y_history["V1"][effective] > 0.0


def test_mind_without_answers_stays_put_in_fallback_and_keeps_retrying():
    arbiter = _AckingArbiter(reply=False)
    world, agents = _run_mind("S1", arbiter, steps=200)
    assert set(world.lane_history["V1"]) == {1}
    assert agents["V1"].status == "fallback" or agents["V1"].pending_request_id is not None
    assert len(arbiter.requests) >= 5
    assert world.cars["V1"].speed_mps < 40 / 3.6 - 2.0


@pytest.mark.parametrize("name", ["S1", "S2", "S3"])
def test_the_filter_does_not_change_ia_when_nobody_is_too_close(name):
    # IA's own gap checks keep everybody well apart, so the filter never steps in: identical trajectories
    bare, filtered = _run_ia(name, steps=400, filtered=False), _run_ia(name, steps=400, filtered=True)
    assert bare.y_history == filtered.y_history
    assert bare.speed_history == filtered.speed_history


def test_an_unsafe_acked_plan_is_caught_by_the_filter():
    # The ACKing stand-in approves V1's direct S1 plan although it cuts in 6 m ahead of V2; unfiltered the cut-in
    # is close, filtered V2 drops back so the two stay at least d_safe + margin apart once V1 is in Lane 2.
    world, _ = _run_mind("S1", _AckingArbiter(), steps=200)
    assert world.min_distance_m >= 5.0
    assert min(world.speed_history["V2"]) < 40 / 3.6 - 1.0  # V2 braked for the cut-in
