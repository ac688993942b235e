"""MARL baseline at run time: the trained shared Q-network turns shared vehicle states into lane and speed targets.

This module is also the single definition of the MARL observation encoding and of the discrete action mapping:
the training environment (`mindcavs.marl.env`) imports `encode_observation` and `ManeuverController` from here, so
what the policy sees and does at run time is exactly what it saw and did in training. It imports only torch,
the standard library and `mindcavs_proto`.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
from mindcavs_proto import LANE_CHANGE_S, Goal, KeepLaneGoal, ReachLaneGoal, RoadSpec, TakeExitGoal
from mindcavs_proto import VEHICLE_LENGTH_M as _VEHICLE_LENGTH_M
from torch import nn

ACTIONS = ("keep", "left", "right", "faster", "slower")
KEEP, LEFT, RIGHT, FASTER, SLOWER = range(len(ACTIONS))
DECISION_STEPS = 5  # one decision every 5 lockstep steps of 0.1 s = 0.5 s; targets are held in between
SPEED_STEP_MPS = 5 / 3.6  # [m/s] how much one "faster" / "slower" changes the target speed (5 km/h)
VEHICLE_LENGTH_M = _VEHICLE_LENGTH_M  # [m] the exit may be entered once the whole body is beside it
# A lane change occupies LANE_CHANGE_S (2.5 s, mindcavs_proto.dynamics): as for every other mode, a new one may only
# start once the previous one has had that long, so MARL cannot chain lane changes faster than the plans of IA,
# FCFS and MIND-CAVs are allowed to.

MAX_OTHERS = 3  # other vehicles encoded (nearest first); missing slots are zeros
DX_SCALE_M = 50.0  # [m] longitudinal normaliser
DV_SCALE_MPS = 5.0  # [m/s] relative-speed normaliser
VLAT_SCALE_MPS = 4.0  # [m/s] lateral-speed normaliser
DIST_SCALE_M = 10.0  # [m] Euclidean-distance normaliser (twice d_safe)
EXIT_SCALE_M = 100.0  # [m] distance-to-exit normaliser
DEADLINE_SCALE_S = 60.0  # [s]
OBS_CLIP = 5.0  # every feature is clipped to [-OBS_CLIP, OBS_CLIP]

EGO_FEATURES = (
    "speed / speed_limit",
    "held target speed / speed_limit",
    "lateral offset from the reported lane's centre / lane_width",
    "lateral speed / 4 m/s",
    "(held target lane - reported lane) / 2",
    "a lane change may start now",
    "time since the last lane change started / LANE_CHANGE_S (1 if none)",
    "(reported lane - 1) / (lanes_count - 1)",
    "a lane exists on the left",
    "a lane may be entered on the right now (exit lane only beside the exit)",
    "goal is reach_lane",
    "goal is take_exit",
    "goal is keep_lane",
    "(goal lane centre y - y) / lane_width / 2",
    "reported lane is the goal lane",
    "road has an exit",
    "(exit entry window start - x) / 100 m",
    "(exit entry window end - x) / 100 m",
    "exit entry window is open at x",
    "time left to the goal's deadline / 60 s (1 without a deadline)",
)
OTHER_FEATURES = (
    "present",
    "dx / 50 m",
    "dy / lane_width / 2",
    "(speed - ego speed) / 5 m/s",
    "lateral speed / 4 m/s",
    "Euclidean distance / 10 m",
    "(reported lane - ego reported lane) / 2",
)
OBS_SIZE = len(EGO_FEATURES) + MAX_OTHERS * len(OTHER_FEATURES)
HIDDEN_SIZES = (128, 128)

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "marl_policy.pt"


class VehicleState(Protocol):
    """What the encoding reads of a vehicle: a BSM, the ego's Observation, or any object with these fields."""

    @property
    def vehicle_id(self) -> str: ...
    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def heading_rad(self) -> float: ...
    @property
    def lane(self) -> int: ...


@dataclass(frozen=True)
class GoalTarget:
    """A goal reduced to what the policy needs: its kind, the lane that satisfies it, and its deadline."""

    kind: str  # "reach_lane" | "take_exit" | "keep_lane"
    lane: int  # paper numbering; for keep_lane the lane the vehicle started in
    deadline_s: float | None = None

    @classmethod
    def from_goal(cls, goal: Goal, road: RoadSpec, start_lane: int) -> GoalTarget:
        """Resolve a structured goal on `road` for a vehicle that starts in `start_lane`."""
        if isinstance(goal, ReachLaneGoal):
            return cls("reach_lane", goal.target_lane(road.lanes_count))
        if isinstance(goal, TakeExitGoal):
            if road.exit_lane is None:
                raise ValueError("goal take_exit needs a road with an exit")
            return cls("take_exit", road.exit_lane, goal.within_s)
        if isinstance(goal, KeepLaneGoal):
            return cls("keep_lane", start_lane)
        raise TypeError(f"unknown goal {goal!r}")

    def satisfied(self, lane: int, sim_time_s: float) -> bool:
        """Whether the goal holds for a vehicle reported in `lane` (keep_lane: always), as the conductor checks it."""
        if self.kind == "keep_lane":
            return True
        if self.deadline_s is not None and sim_time_s > self.deadline_s + 1e-9:
            return False
        return lane == self.lane


def exit_window_m(road: RoadSpec) -> tuple[float, float] | None:
    """Range of centre x in which the whole body is beside the exit lane, or None without an exit."""
    if road.exit is None:
        return None
    half = VEHICLE_LENGTH_M / 2
    return road.exit.start_x_m + half, road.exit.start_x_m + road.exit.length_m - half


def lane_enterable(lane: int, x_m: float, road: RoadSpec) -> bool:
    """Whether a vehicle centred at `x_m` may steer into `lane` (the exit lane only beside the exit)."""
    if 1 <= lane <= road.lanes_count:
        return True
    window = exit_window_m(road)
    return window is not None and lane == road.exit_lane and window[0] <= x_m <= window[1]


def _clip(value: float, bound: float = OBS_CLIP) -> float:
    return max(-bound, min(bound, value))


def encode_observation(
    ego: VehicleState,
    others: Sequence[VehicleState],
    road: RoadSpec,
    goal: GoalTarget,
    held_lane: int,
    held_speed_mps: float,
    sim_time_s: float,
    since_change_s: float | None = None,
) -> list[float]:
    """The fixed-size normalised observation vector (OBS_SIZE floats; see EGO_FEATURES and OTHER_FEATURES).

    `others` are the shared states of the other vehicles (the ego's own entry, if present, is skipped); the
    MAX_OTHERS nearest by Euclidean distance are encoded, nearest first (ties by vehicle id). `since_change_s` is
    the time since the vehicle's last lane change started (None: none yet).
    """
    w = road.lane_width_m
    limit = road.speed_limit_mps
    n = road.lanes_count
    lane_y = (ego.lane - 1) * w
    v_lat = ego.speed_mps * math.sin(ego.heading_rad)
    window = exit_window_m(road)
    if goal.deadline_s is None:
        time_left = 1.0
    else:
        time_left = max(0.0, min(1.0, (goal.deadline_s - sim_time_s) / DEADLINE_SCALE_S))
    features = [
        ego.speed_mps / limit,
        held_speed_mps / limit,
        (ego.y_m - lane_y) / w,
        v_lat / VLAT_SCALE_MPS,
        (held_lane - ego.lane) / 2,
        1.0 if since_change_s is None or since_change_s >= LANE_CHANGE_S - 1e-9 else 0.0,
        1.0 if since_change_s is None else min(1.0, since_change_s / LANE_CHANGE_S),
        (ego.lane - 1) / max(1, n - 1),
        1.0 if ego.lane > 1 else 0.0,
        1.0 if lane_enterable(ego.lane + 1, ego.x_m, road) else 0.0,
        1.0 if goal.kind == "reach_lane" else 0.0,
        1.0 if goal.kind == "take_exit" else 0.0,
        1.0 if goal.kind == "keep_lane" else 0.0,
        ((goal.lane - 1) * w - ego.y_m) / w / 2,
        1.0 if ego.lane == goal.lane else 0.0,
        1.0 if window is not None else 0.0,
        (window[0] - ego.x_m) / EXIT_SCALE_M if window else 0.0,
        (window[1] - ego.x_m) / EXIT_SCALE_M if window else 0.0,
        1.0 if window is not None and window[0] <= ego.x_m <= window[1] else 0.0,
        time_left,
    ]
    rest = [o for o in others if o.vehicle_id != ego.vehicle_id]
    dist = {o.vehicle_id: math.hypot(o.x_m - ego.x_m, o.y_m - ego.y_m) for o in rest}
    rest.sort(key=lambda o: (dist[o.vehicle_id], o.vehicle_id))
    for o in rest[:MAX_OTHERS]:
        features += [
            1.0,
            (o.x_m - ego.x_m) / DX_SCALE_M,
            (o.y_m - ego.y_m) / w / 2,
            (o.speed_mps - ego.speed_mps) / DV_SCALE_MPS,
            o.speed_mps * math.sin(o.heading_rad) / VLAT_SCALE_MPS,
            dist[o.vehicle_id] / DIST_SCALE_M,
            (o.lane - ego.lane) / 2,
        ]
    features += [0.0] * (OBS_SIZE - len(features))
    return [_clip(float(f)) for f in features]


class ManeuverController:
    """Holds one vehicle's (target_lane, target_speed) and maps the discrete actions onto them.

    keep: hold both targets. left / right: target the lane left / right of the *reported* lane; a lane that does
    not exist, the exit lane away from the exit, or a lane change less than LANE_CHANGE_S after the previous one
    started turns the action into keep. faster / slower: the held target
    speed ± SPEED_STEP_MPS, within [0, speed limit]. A vehicle whose lane or exit goal holds is held (keep),
    whatever the network says: the goal is reached and the run ends there.
    """

    def __init__(self, goal: GoalTarget, lane: int, speed_mps: float, road: RoadSpec) -> None:
        self.goal = goal
        self.road = road
        self.target_lane = lane
        self.target_speed_mps = max(0.0, min(road.speed_limit_mps, speed_mps))
        self.change_started_s: float | None = None

    def since_change_s(self, sim_time_s: float) -> float | None:
        """Time since the last lane change started, None if there was none."""
        return None if self.change_started_s is None else sim_time_s - self.change_started_s

    def may_change_lane(self, sim_time_s: float) -> bool:
        """Whether a new lane change may start (none yet, or the last one started LANE_CHANGE_S ago or more)."""
        since = self.since_change_s(sim_time_s)
        return since is None or since >= LANE_CHANGE_S - 1e-9

    def apply(self, action: int, ego: VehicleState, sim_time_s: float) -> tuple[int, float]:
        """Apply one decision and return the new (target_lane, target_speed_mps)."""
        if not 0 <= int(action) < len(ACTIONS):
            raise ValueError(f"action {action!r} is not one of 0..{len(ACTIONS) - 1} ({', '.join(ACTIONS)})")
        if self.goal.kind != "keep_lane" and self.goal.satisfied(ego.lane, sim_time_s):
            action = KEEP
        if action in (LEFT, RIGHT):
            lane = ego.lane + (-1 if action == LEFT else 1)
            if self.may_change_lane(sim_time_s) and lane_enterable(lane, ego.x_m, self.road):
                self.target_lane = lane
                self.change_started_s = sim_time_s
        elif action == FASTER:
            self.target_speed_mps = min(self.road.speed_limit_mps, self.target_speed_mps + SPEED_STEP_MPS)
        elif action == SLOWER:
            self.target_speed_mps = max(0.0, self.target_speed_mps - SPEED_STEP_MPS)
        return self.target_lane, self.target_speed_mps


def build_network(hidden: Sequence[int] = HIDDEN_SIZES) -> nn.Sequential:
    """The Q-network: an MLP from OBS_SIZE features to one value per action."""
    layers: list[nn.Module] = []
    size = OBS_SIZE
    for h in hidden:
        layers += [nn.Linear(size, h), nn.ReLU()]
        size = h
    layers.append(nn.Linear(size, len(ACTIONS)))
    return nn.Sequential(*layers)


def sidecar_path(weights: Path) -> Path:
    """The JSON metadata file that ships next to a weights file."""
    return weights.with_suffix(".json")


def load_network(path: str | Path | None = None) -> tuple[nn.Sequential, dict]:
    """Load a weights file (state_dict) and its JSON sidecar; ValueError if they do not match this code."""
    weights = Path(path) if path is not None else DEFAULT_WEIGHTS
    meta_path = sidecar_path(weights)
    if not weights.is_file() or not meta_path.is_file():
        raise FileNotFoundError(f"MARL weights {weights} or their sidecar {meta_path} are missing")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    spec = meta.get("observation", {})
    if spec.get("size") != OBS_SIZE or tuple(meta.get("actions", ())) != ACTIONS:
        raise ValueError(
            f"{weights}: trained for observation size {spec.get('size')} and actions {meta.get('actions')}, "
            f"this code has {OBS_SIZE} and {list(ACTIONS)}"
        )
    if meta.get("decision_steps") != DECISION_STEPS:
        raise ValueError(f"{weights}: trained with a decision every {meta.get('decision_steps')} steps, "
                         f"this code decides every {DECISION_STEPS}")
    net = build_network(tuple(meta.get("hidden_sizes", HIDDEN_SIZES)))
    net.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    net.eval()
    return net, meta


class MarlPolicy:
    """One vehicle's MARL policy for one run: greedy in the shared Q-network, one decision every 0.5 s.

    Usage (one instance per vehicle and run): `policy = MarlPolicy.load(goal)`, then every step
    `target_lane, target_speed_mps = policy.act(obs, tick_bsms, road)`. `epsilon > 0` makes the policy pick a
    uniformly random action with that probability at each decision, from a generator seeded with `seed`.
    """

    def __init__(self, net: nn.Module, goal: Goal, *, epsilon: float = 0.0, seed: int = 0) -> None:
        self._net = net
        self.goal = goal
        self.epsilon = epsilon
        self._seed = seed
        self.reset()

    @classmethod
    def load(
        cls, goal: Goal, path: str | Path | None = None, *, epsilon: float = 0.0, seed: int = 0
    ) -> MarlPolicy:
        """The policy with the shipped weights (or the weights file at `path`) for a vehicle with `goal`."""
        net, _meta = load_network(path)
        return cls(net, goal, epsilon=epsilon, seed=seed)

    def reset(self) -> None:
        """Forget the held targets and the start lane (a new run)."""
        self._controller: ManeuverController | None = None
        self._rng = random.Random(self._seed)
        self.decisions = 0

    def act(self, obs: VehicleState, tick_bsms: Sequence[VehicleState], road: RoadSpec) -> tuple[int, float]:
        """(target_lane, target_speed_mps) for this step.

        `obs` is the ego's Observation (its own pose, speed and lane), `tick_bsms` the step's shared vehicle
        states (the ego's own BSM among them is ignored). A new decision is taken on the first call and at every
        step that is a multiple of DECISION_STEPS; in between the targets are held.
        """
        step = int(getattr(obs, "step", 0))
        sim_time_s = float(getattr(obs, "sim_time_s", 0.0))
        if self._controller is None:
            target = GoalTarget.from_goal(self.goal, road, obs.lane)
            self._controller = ManeuverController(target, obs.lane, obs.speed_mps, road)
        elif step % DECISION_STEPS != 0:
            return self._controller.target_lane, self._controller.target_speed_mps
        c = self._controller
        x = encode_observation(obs, tick_bsms, road, c.goal, c.target_lane, c.target_speed_mps, sim_time_s,
                               c.since_change_s(sim_time_s))
        if self.epsilon > 0 and self._rng.random() < self.epsilon:
            action = self._rng.randrange(len(ACTIONS))
        else:
            with torch.no_grad():
                action = int(torch.argmax(self._net(torch.tensor([x], dtype=torch.float32))[0]).item())
        self.decisions += 1
        return c.apply(action, obs, sim_time_s)
