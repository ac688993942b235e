"""PettingZoo ParallelEnv over the conductor's World: the scenario vehicles as agents of the MARL baseline.

It uses the services in-process through their public module APIs only: `sim_conductor.public` (World, goals)
and `vehicle_agent.public` (the MARL policy's actions, observation encoding and controller).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from mindcavs_proto import (
    BSM,
    KeepLaneGoal,
    ReachLaneGoal,
    ScenarioSpec,
    TakeExitGoal,
    VehicleSpec,
    load_scenario,
)
from pettingzoo import ParallelEnv
from sim_conductor.public import World, frame_from_bsms, vehicle_goal_satisfied
from vehicle_agent.public import (
    ACTIONS,
    DECISION_STEPS,
    OBS_CLIP,
    OBS_SIZE,
    SPEED_STEP_MPS,
    FilterParams,
    GoalTarget,
    ManeuverController,
    SafetyFilter,
    encode_observation,
    exit_window_m,
    observe,
)

from mindcavs.traffic import TrafficParams, generate

DEFAULT_SCENARIOS = ("S1", "S2", "S3")


@dataclass(frozen=True)
class RewardParams:
    """Per-agent reward of one decision (0.5 s); see docs/marl.md."""

    progress: float = 1.0  # per lane of lateral progress toward the goal lane's centre (negative when moving away)
    time_cost: float = 0.02  # per decision while a lane / exit goal is not reached
    gap_violation: float = 1.0  # per 0.1 s frame in which the vehicle is closer than d_safe to another one
    proximity: float = 0.1  # at a decision, times (2 d_safe - d) / d_safe for a nearest vehicle closer than 2 d_safe
    braking: float = 0.2  # per SPEED_STEP_MPS (5 km/h) of speed lost over the decision
    lane_change: float = 0.05  # per lane change started (no weaving for its own sake)
    keep_lane_offset: float = 0.3  # keep-lane agents: per decision, per lane of lateral offset from the start lane
    speed_deviation: float = 0.5  # keep-lane agents: per decision, per speed limit of |speed - start speed|
    goal_bonus: float = 5.0  # when the goal first holds
    missed_goal: float = 5.0  # an exit passed or a deadline missed: the goal can no longer be reached
    crash: float = 10.0  # bodies touched (highway-env's collision); the episode ends


@dataclass(frozen=True)
class RandomizationParams:
    """How training episodes vary the scenario (seeded by the env's generator)."""

    exact_fraction: float = 0.3  # share of episodes that keep the scenario's own layout and goals (jittered)
    jitter_x_m: float = 1.0  # exact episodes: ± uniform longitudinal jitter per vehicle
    jitter_speed_mps: float = 0.3  # exact episodes: ± uniform speed jitter per vehicle
    offset_x_m: float = 12.0  # random episodes: ± uniform longitudinal offset per vehicle around the base
    base_x_m: float = 50.0  # random episodes: base position (the scenarios start at 50-56 m)
    exit_base_x_m: tuple[float, float] = (40.0, 360.0)  # base position range when a vehicle must take the exit
    speed_mps: tuple[float, float] = (9.5, 12.5)  # random episodes: uniform initial speed (34-45 km/h)
    min_distance_m: float = 7.0  # initial Euclidean distance between any two vehicles, at least
    p_keep: float = 0.3  # goal probabilities per vehicle in random episodes (renormalised without an exit)
    p_exit: float = 0.15
    exit_deadline_s: float = 60.0
    # Generated traffic (mindcavs.traffic, as the traffic suite evaluates on): this share of episodes is a
    # generated highway instead of a scenario variant. Its generator seed is drawn at or above
    # traffic_seed_base, far from every seed an evaluation uses.
    traffic_fraction: float = 0.0
    traffic_vehicles: tuple[int, ...] = (8, 12, 16, 24)
    traffic_connected_shares: tuple[float, ...] = (1.0, 0.5)
    traffic_seed_base: int = 1_000_000


@dataclass
class _Agent:
    target: GoalTarget
    controller: ManeuverController
    start_speed_mps: float
    done: bool = False
    reached: bool = False
    violation_frames: int = 0


def _goal_distance_lanes(target: GoalTarget, y_m: float, lane_width_m: float) -> float:
    return abs((target.lane - 1) * lane_width_m - y_m) / lane_width_m


class MarlHighwayEnv(ParallelEnv):
    """The scenario's vehicles as agents on the conductor's World, one decision every DECISION_STEPS steps (0.5 s).

    Observation: `vehicle_agent.marl_policy.encode_observation` of the shared vehicle states (OBS_SIZE floats in
    [-OBS_CLIP, OBS_CLIP]). Actions: Discrete(5) = ACTIONS, mapped by `ManeuverController` exactly as the runtime
    policy maps them; the targets are applied at every 0.1 s step of the World. An agent terminates when its goal
    holds (or can no longer hold); the episode ends when every lane / exit goal is done (keep-lane agents then
    terminate), at a crash, or at the scenario's timeout (truncation). `reset(options={"scenario": "S1",
    "randomize": False})` plays one scenario exactly as written.
    """

    metadata = {"name": "mindcavs_marl_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        scenarios: Sequence[str | ScenarioSpec] = DEFAULT_SCENARIOS,
        *,
        randomize: bool = True,
        reward: RewardParams = RewardParams(),
        randomization: RandomizationParams = RandomizationParams(),
        perception_noise: tuple[float, float] = (0.0, 0.0),
        safety_filter: bool = False,
        seed: int = 0,
    ) -> None:
        specs = [s if isinstance(s, ScenarioSpec) else load_scenario(s) for s in scenarios]
        if not specs:
            raise ValueError("need at least one scenario")
        ids = [v.vehicle_id for v in specs[0].vehicles if v.connected]
        for s in specs[1:]:
            if [v.vehicle_id for v in s.vehicles if v.connected] != ids:
                raise ValueError(f"scenario {s.name}: vehicle ids {[v.vehicle_id for v in s.vehicles]} != {ids}")
        if randomization.traffic_fraction > 0:  # generated traffic names its connected vehicles V1, V2, ...
            more = [f"V{i}" for i in range(1, max(randomization.traffic_vehicles) + 1)]
            ids = ids + [a for a in more if a not in ids]
        self.scenarios = {s.name: s for s in specs}
        self.randomize = randomize
        self.reward_params = reward
        self.randomization = randomization
        self.perception_noise = perception_noise  # σ of other vehicles' (x, y) [m] and speed [m/s] in observations
        # The node's safety filter (its lane-change gate and speed bound) between each agent's held targets and
        # the world, every 0.1 s step, as in a run: the policy learns what the stack lets it do.
        self.safety_filter = safety_filter
        self._filters: dict[str, SafetyFilter] = {}
        self.possible_agents = list(ids)
        self.agents: list[str] = []
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng([seed, 1])
        self._world: World | None = None
        self._spec: ScenarioSpec | None = None
        self._state: dict[str, _Agent] = {}
        self._bsms: tuple[BSM, ...] = ()
        self._decisions = 0
        self._max_decisions = 0

    # --- spaces ---------------------------------------------------------------------------------------------------

    @functools.cache  # noqa: B019 - one space object per agent, as the API test demands
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-OBS_CLIP, OBS_CLIP, shape=(OBS_SIZE,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(len(ACTIONS))

    # --- episode --------------------------------------------------------------------------------------------------

    @property
    def world(self) -> World:
        """The World of the current episode."""
        if self._world is None:
            raise RuntimeError("call reset() first")
        return self._world

    @property
    def episode_scenario(self) -> ScenarioSpec:
        """The (possibly randomised) scenario of the current episode."""
        if self._spec is None:
            raise RuntimeError("call reset() first")
        return self._spec

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._noise_rng = np.random.default_rng([seed, 1])
        options = options or {}
        names = sorted(self.scenarios)
        name = options.get("scenario") or names[int(self._rng.integers(len(names)))]
        base = self.scenarios[name]
        randomize = bool(options.get("randomize", self.randomize))
        r = self.randomization
        # drawn only when traffic is asked for, so that training without it keeps its random stream
        traffic = randomize and r.traffic_fraction > 0 and not options.get("scenario")
        if traffic and self._rng.random() < r.traffic_fraction:
            spec = generate(TrafficParams(
                vehicles=int(self._rng.choice(r.traffic_vehicles)),
                connected_share=float(self._rng.choice(r.traffic_connected_shares)),
                lanes=base.road.lanes_count, seed=r.traffic_seed_base + int(self._rng.integers(1_000_000)),
            ))
        else:
            spec = sample_episode(base, self._rng, r) if randomize else base
        self._spec = spec
        self._world = World(spec, seed=int(self._rng.integers(2**31)))
        road = spec.road
        self._state = {}
        for v in spec.vehicles:
            if not v.connected:  # background traffic: highway-env's own models drive it
                continue
            target = GoalTarget.from_goal(v.goal, road, v.lane)
            self._state[v.vehicle_id] = _Agent(target, ManeuverController(target, v.lane, v.speed_mps, road),
                                               v.speed_mps)
        if self.safety_filter:
            params = FilterParams(dt_s=spec.dt_s, d_safe_m=spec.d_safe_m)
            self._filters = {a: SafetyFilter(road, params) for a in self._state}
        self._decisions = 0
        self._max_decisions = int(round(spec.timeout_s / (spec.dt_s * DECISION_STEPS)))
        self._bsms = self._world.bsms()
        self.agents = [a for a in self.possible_agents if a in self._state]
        obs = {a: self._observe(a) for a in self.agents}
        infos = {a: self._info(a) for a in self.agents}
        return obs, infos

    def step(self, actions: dict[str, Any]):
        world = self.world
        spec = self.episode_scenario
        p = self.reward_params
        live = list(self.agents)
        t_s = world.sim_time_s
        by_id = {b.vehicle_id: b for b in self._bsms}
        changed: set[str] = set()
        for a in live:
            if a in actions:
                c = self._state[a].controller
                started_before = c.change_started_s
                c.apply(int(actions[a]), by_id[a], t_s)
                if c.change_started_s != started_before:
                    changed.add(a)
        before = {b.vehicle_id: b for b in self._bsms}
        vehicles = list(zip(world.vehicle_ids, world.road.vehicles, strict=True))
        violations = dict.fromkeys(world.vehicle_ids, 0)
        for _ in range(DECISION_STEPS):
            step_bsms = world.bsms() if self.safety_filter else ()
            for vid, st in self._state.items():
                lane, speed = st.controller.target_lane, st.controller.target_speed_mps
                offset_m = 0.0
                if self.safety_filter:  # the filter and its lateral clearance, as the vehicle agent applies them
                    obs = observe(vid, step_bsms, spec.road, world.step, world.sim_time_s, with_scene=False)
                    lane, speed, _info = self._filters[vid].filter(obs, lane, speed)
                    offset_m = self._filters[vid].lateral_offset(obs, lane)
                world.apply_control(vid, lane, speed, lateral_offset_m=offset_m)
            world.advance()
            for vid, d in _nearest_distances(vehicles).items():
                if d < spec.d_safe_m - 1e-9:
                    violations[vid] += 1
        self._decisions += 1
        self._bsms = world.bsms()
        now = {b.vehicle_id: b for b in self._bsms}
        frame = frame_from_bsms(world.step, world.sim_time_s, self._bsms)
        nearest = _nearest_distances(vehicles)
        crashed = {vid for vid, v in vehicles if v.crashed}
        w = spec.road.lane_width_m
        window = exit_window_m(spec.road)

        rewards: dict[str, float] = {}
        terminated: dict[str, bool] = {}
        for a in live:
            st = self._state[a]
            b0, b1 = before[a], now[a]
            r = p.progress * (
                _goal_distance_lanes(st.target, b0.y_m, w) - _goal_distance_lanes(st.target, b1.y_m, w)
            )
            r -= p.gap_violation * violations[a]
            st.violation_frames += violations[a]
            d_prox = 2 * spec.d_safe_m
            if nearest[a] < d_prox:
                r -= p.proximity * (d_prox - nearest[a]) / spec.d_safe_m
            r -= p.braking * max(0.0, b0.speed_mps - b1.speed_mps) / SPEED_STEP_MPS
            if a in changed:
                r -= p.lane_change
            done = False
            if st.target.kind == "keep_lane":
                r -= p.keep_lane_offset * _goal_distance_lanes(st.target, b1.y_m, w)
                r -= p.speed_deviation * abs(b1.speed_mps - st.start_speed_mps) / spec.road.speed_limit_mps
            else:
                r -= p.time_cost
                if vehicle_goal_satisfied(spec, a, frame):
                    r += p.goal_bonus
                    st.reached = done = True
                elif _goal_missed(st.target, b1, world.sim_time_s, window, spec.road.exit_lane):
                    r -= p.missed_goal
                    done = True
            if a in crashed:
                r -= p.crash
            rewards[a] = float(r)
            terminated[a] = done
            st.done = done
        targets_done = all(st.done for st in self._state.values() if st.target.kind != "keep_lane")
        if crashed or targets_done:
            terminated = dict.fromkeys(live, True)
        truncate = self._decisions >= self._max_decisions
        truncated = {a: truncate and not terminated[a] for a in live}
        for a in live:
            if terminated[a] or truncated[a]:
                self._state[a].done = True
        obs = {a: self._observe(a) for a in live}
        infos = {a: self._info(a) for a in live}
        self.agents = [a for a in live if not (terminated[a] or truncated[a])]
        return obs, rewards, terminated, truncated, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        self._world = None

    # --- helpers --------------------------------------------------------------------------------------------------

    def _observe(self, agent: str) -> np.ndarray:
        spec = self.episode_scenario
        by_id = {b.vehicle_id: b for b in self._bsms}
        ego = by_id[agent]
        others: list[BSM] = [b for b in self._bsms if b.vehicle_id != agent]
        sigma_pos, sigma_v = self.perception_noise
        if sigma_pos > 0 or sigma_v > 0:
            noise = self._noise_rng.normal(size=(len(others), 3))
            others = [
                b.model_copy(update={
                    "x_m": b.x_m + sigma_pos * n[0], "y_m": b.y_m + sigma_pos * n[1],
                    "speed_mps": max(0.0, b.speed_mps + sigma_v * n[2]),
                })
                for b, n in zip(others, noise, strict=True)
            ]
        c = self._state[agent].controller
        t_s = self.world.sim_time_s
        x = encode_observation(ego, others, spec.road, c.goal, c.target_lane, c.target_speed_mps, t_s,
                               c.since_change_s(t_s))
        return np.asarray(x, dtype=np.float32)

    def _info(self, agent: str) -> dict[str, Any]:
        st = self._state[agent]
        return {"goal": st.target.kind, "goal_lane": st.target.lane, "reached": st.reached,
                "violation_frames": st.violation_frames, "scenario": self.episode_scenario.name,
                "sim_time_s": self.world.sim_time_s}

    def episode_success(self) -> bool:
        """Whether every lane / exit goal of the current episode has been reached."""
        return all(st.reached for st in self._state.values() if st.target.kind != "keep_lane")


def _nearest_distances(vehicles: Sequence[tuple[str, Any]]) -> dict[str, float]:
    """Per vehicle, the Euclidean centre distance to its nearest other vehicle (inf if alone)."""
    nearest = {vid: math.inf for vid, _ in vehicles}
    for i, (a, va) in enumerate(vehicles):
        for b, vb in vehicles[i + 1 :]:
            d = math.hypot(va.position[0] - vb.position[0], va.position[1] - vb.position[1])
            nearest[a] = min(nearest[a], d)
            nearest[b] = min(nearest[b], d)
    return nearest


def _goal_missed(target: GoalTarget, bsm: BSM, sim_time_s: float, window: tuple[float, float] | None,
                 exit_lane: int | None) -> bool:
    """An exit goal that can no longer hold: past the exit's entry window outside the exit lane, or too late."""
    if target.kind != "take_exit":
        return False
    if target.deadline_s is not None and sim_time_s > target.deadline_s + 1e-9:
        return True
    return window is not None and bsm.x_m > window[1] and bsm.lane != exit_lane


def sample_episode(base: ScenarioSpec, rng: np.random.Generator, params: RandomizationParams) -> ScenarioSpec:
    """A training variant of `base`: its own layout and goals jittered, or random lanes, offsets and goals.

    Vehicle ids, the road, the timeout and the metric thresholds stay those of `base`.
    """
    road = base.road
    n = road.lanes_count
    if rng.random() < params.exact_fraction:
        vehicles = [
            v.model_copy(update={
                "x_m": max(0.0, v.x_m + rng.uniform(-params.jitter_x_m, params.jitter_x_m)),
                "speed_mps": max(0.0, v.speed_mps + rng.uniform(-params.jitter_speed_mps, params.jitter_speed_mps)),
            })
            for v in base.vehicles
        ]
        return base.model_copy(update={"vehicles": tuple(vehicles)})
    p_exit = params.p_exit if road.exit is not None else 0.0
    kinds: list[str] = []
    for _ in base.vehicles:
        u = rng.random() * (1.0 if road.exit is not None else 1.0 - params.p_exit)
        kinds.append("keep" if u < params.p_keep else "exit" if u < params.p_keep + p_exit else "lane")
    if all(k == "keep" for k in kinds):
        kinds[int(rng.integers(len(kinds)))] = "lane"
    lo, hi = params.exit_base_x_m if "exit" in kinds else (params.base_x_m, params.base_x_m)
    base_x = rng.uniform(lo, hi)
    for _attempt in range(100):
        lanes = [int(rng.integers(1, n + 1)) for _ in base.vehicles]
        xs = [base_x + rng.uniform(-params.offset_x_m, params.offset_x_m) for _ in base.vehicles]
        ok = all(
            math.hypot(xs[i] - xs[j], (lanes[i] - lanes[j]) * road.lane_width_m) >= params.min_distance_m
            for i in range(len(xs)) for j in range(i + 1, len(xs))
        )
        if ok:
            break
    vehicles = []
    for v, kind, lane, x in zip(base.vehicles, kinds, lanes, xs, strict=True):
        if kind == "keep":
            goal: Any = KeepLaneGoal()
        elif kind == "exit":
            goal = TakeExitGoal(within_s=params.exit_deadline_s)
        else:
            choices = [k for k in range(1, n + 1) if k != lane]
            goal = ReachLaneGoal(lane=int(choices[int(rng.integers(len(choices)))]))
        vehicles.append(VehicleSpec(vehicle_id=v.vehicle_id, lane=lane, x_m=max(0.0, x),
                                    speed_mps=float(rng.uniform(*params.speed_mps)), goal=goal,
                                    priority_class=v.priority_class))
    return ScenarioSpec.model_validate({**base.model_dump(), "vehicles": [v.model_dump() for v in vehicles]})
