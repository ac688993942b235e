"""Generated traffic scenarios: a seeded, physically sensible multi-lane highway written as a plain scenario TOML."""

from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass

from mindcavs_proto import VEHICLE_LENGTH_M, KeepLaneGoal, ReachLaneGoal, ScenarioSpec

SPEED_LIMIT_MPS = 50 / 3.6  # the paper's MEC speed bound, as in S1-S4
NOMINAL_SPEED_MPS = 40 / 3.6  # initial speed of S1-S4; generated vehicles start within ± SPEED_SPREAD_MPS of it
SPEED_SPREAD_MPS = 0.5
SAFE_TIME_GAP_S = 1.5  # same-lane headway at the start: highway-env's IDM time gap (IDMVehicle.TIME_WANTED)
STAGGER_MARGIN_M = 1.0  # adjacent-lane stagger beyond d_safe and the jitter, so no start is level with a neighbour
FIRST_X_M = 50.0  # rearmost starting position (S1-S4 start at 50-80 m)
ROAD_END_MARGIN_M = 100.0
DEFAULT_TIMEOUT_S = 60.0
DEFAULT_JITTER_POSITION_M = 1.0
DEFAULT_JITTER_SPEED_MPS = 0.3
DEFAULT_REGION_OVERLAP_M = 100.0
MAX_REGIONS = 16
_DECIMALS = 2


@dataclass(frozen=True)
class TrafficParams:
    """What a generated scenario is made from; the same parameters always give the same file."""

    vehicles: int
    connected_share: float = 1.0
    goal_share: float = 0.5
    lanes: int = 4
    seed: int = 0
    d_safe_m: float = 5.0
    lane_width_m: float = 4.0
    timeout_s: float = DEFAULT_TIMEOUT_S
    jitter_position_m: float = DEFAULT_JITTER_POSITION_M
    jitter_speed_mps: float = DEFAULT_JITTER_SPEED_MPS
    regions: int = 1  # MEC regions along the road (one arbiter each)
    region_overlap_m: float = DEFAULT_REGION_OVERLAP_M
    # Traffic is measured over a fixed horizon: a run that stopped when its goals held would compare its busiest
    # seconds (every lane change) with a whole run of a mode that never finishes.
    stop_at_goals: bool = False

    def check(self) -> None:
        """ValueError naming the first setting that is out of range."""
        if self.vehicles < 1:
            raise ValueError(f"--vehicles must be at least 1, got {self.vehicles}")
        if not 2 <= self.lanes <= 8:
            raise ValueError(f"--lanes must be 2..8 (a lane goal needs another lane), got {self.lanes}")
        for name, share in (("--connected-share", self.connected_share), ("--goal-share", self.goal_share)):
            if not 0.0 <= share <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {share}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.jitter_position_m < 0 or self.jitter_speed_mps < 0:
            raise ValueError("jitter bounds must be >= 0")
        if not 1 <= self.regions <= MAX_REGIONS:
            raise ValueError(f"--regions must be 1..{MAX_REGIONS}, got {self.regions}")
        if self.region_overlap_m < 0:
            raise ValueError(f"--region-overlap-m must be >= 0, got {self.region_overlap_m}")

    @property
    def name(self) -> str:
        """Scenario name: density, shares and seed (no '-': run ids join name, mode and seed with '-')."""
        return (f"traffic_n{self.vehicles}_c{round(self.connected_share * 100)}"
                f"_g{round(self.goal_share * 100)}_s{self.seed}" + (f"_r{self.regions}" if self.regions > 1 else ""))

    @property
    def stagger_m(self) -> float:
        """Longitudinal offset between adjacent lanes: beyond d_safe even when both starts jitter toward each other."""
        return self.d_safe_m + 2 * self.jitter_position_m + STAGGER_MARGIN_M

    @property
    def lane_spacing_m(self) -> float:
        """Distance between consecutive starts in one lane: a safe headway at the fastest initial speed, or the
        spacing that keeps every lane's stagger, whichever is larger."""
        fastest_mps = NOMINAL_SPEED_MPS + SPEED_SPREAD_MPS + self.jitter_speed_mps
        headway_m = VEHICLE_LENGTH_M + self.d_safe_m + SAFE_TIME_GAP_S * fastest_mps + 2 * self.jitter_position_m
        return math.ceil(max(headway_m, self.lanes * self.stagger_m))


def generate(params: TrafficParams) -> ScenarioSpec:
    """A highway of `params.lanes` lanes with `params.vehicles` vehicles, drawn from `params.seed`.

    Layout: lane k (0 = leftmost) holds its vehicles `lane_spacing_m` apart from FIRST_X_M + k * stagger_m, so no
    two starts in one lane are closer than a safe headway and no start is within d_safe (longitudinally) of one
    in an adjacent lane, with the jitter included. The seed decides how the vehicles are spread over the lanes,
    their initial speeds (NOMINAL ± SPEED_SPREAD), which are connected (round(share * N) of them), which
    connected vehicles get a lane goal (round(goal_share * connected)) and which lane each goal names.
    Connected vehicles are V1, V2, ... and background vehicles H1, H2, ... in order of starting position.
    """
    params.check()
    rng = random.Random(f"mindcavs-traffic:{params.vehicles}:{params.connected_share}:{params.goal_share}:"
                        f"{params.lanes}:{params.seed}")
    per_lane = [params.vehicles // params.lanes] * params.lanes
    for lane in rng.sample(range(params.lanes), params.vehicles % params.lanes):
        per_lane[lane] += 1
    starts = sorted(
        (FIRST_X_M + k * params.stagger_m + m * params.lane_spacing_m, k + 1)
        for k in range(params.lanes) for m in range(per_lane[k])
    )
    n_connected = round(params.connected_share * params.vehicles)
    connected = set(rng.sample(range(params.vehicles), n_connected))
    with_goal = set(rng.sample(sorted(connected), round(params.goal_share * n_connected)))
    vehicles, next_v, next_h = [], 1, 1
    for index, (x_m, lane) in enumerate(starts):
        speed_mps = round(NOMINAL_SPEED_MPS + rng.uniform(-SPEED_SPREAD_MPS, SPEED_SPREAD_MPS), _DECIMALS)
        spec: dict[str, object] = {"lane": lane, "x_m": round(x_m, _DECIMALS), "speed_mps": speed_mps}
        if index in connected:
            spec["vehicle_id"], next_v = f"V{next_v}", next_v + 1
            if index in with_goal:
                goal_lane = rng.choice([k for k in range(1, params.lanes + 1) if k != lane])
                spec["goal"] = f"move to lane {goal_lane}"
            else:
                spec["goal"] = "keep lane"
        else:
            spec["vehicle_id"], next_h = f"H{next_h}", next_h + 1
            spec["goal"] = "keep lane"
            spec["connected"] = False
        vehicles.append(spec)
    last_x_m = max(x for x, _ in starts)
    length_m = max(1500.0, math.ceil(last_x_m + params.timeout_s * SPEED_LIMIT_MPS + ROAD_END_MARGIN_M))
    data: dict[str, object] = {
        "name": params.name,
        "description": (f"Generated traffic: {params.vehicles} vehicles on {params.lanes} lanes, {n_connected} "
                        f"connected, {len(with_goal)} with a lane goal (seed {params.seed})"),
        "timeout_s": params.timeout_s,
        "d_safe_m": params.d_safe_m,
        "road": {"lanes_count": params.lanes, "lane_width_m": params.lane_width_m, "length_m": length_m,
                 "speed_limit_mps": round(SPEED_LIMIT_MPS, 4)},
        "vehicles": vehicles,
    }
    if not params.stop_at_goals:
        data["stop_at_goals"] = False
    if params.jitter_position_m or params.jitter_speed_mps:
        data["jitter"] = {"position_m": params.jitter_position_m, "speed_mps": params.jitter_speed_mps}
    if params.regions > 1:
        # Boundaries split evenly the stretch the traffic covers in the run (from the first start to where the
        # front would be at the nominal speed at the timeout), so vehicles cross them while they drive.
        end_m = last_x_m + params.timeout_s * NOMINAL_SPEED_MPS
        span_m = (end_m - FIRST_X_M) / params.regions
        data["regions"] = {
            "names": [f"r{i}" for i in range(1, params.regions + 1)],
            "boundaries_m": [round(FIRST_X_M + i * span_m) * 1.0 for i in range(1, params.regions)],
            "overlap_m": params.region_overlap_m,
        }
    return ScenarioSpec.model_validate(data)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    return json.dumps(value)  # a TOML basic string is a JSON string for the characters used here


def _toml_list(values: list[object]) -> str:
    return "[" + ", ".join(_toml_value(v) for v in values) + "]"


def to_toml(spec: ScenarioSpec, command: str = "") -> str:
    """A generated scenario as a readable TOML file (the layout of the shipped S1-S4), loadable by `load_scenario`.

    Writes the fields a generated scenario sets (lane and keep-lane goals, no priority classes, no exit).
    """
    data = spec.model_dump(mode="json")
    lines = [f"# {spec.description}."]
    if command:
        lines += [f"# Written by `{command}`;", "# edit freely, it is an ordinary scenario file."]
    for key in ("name", "description", "timeout_s", "dt_s", "d_safe_m", "d_conf_m", "delta_b_kmh",
                "braking_window_s"):
        lines.append(f"{key} = {_toml_value(data[key])}")
    if not spec.stop_at_goals:
        lines += ["# the run lasts timeout_s even once every goal holds, so modes share one horizon",
                  "stop_at_goals = false"]
    lines += ["", "[road]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in data["road"].items() if v is not None]
    if spec.jitter is not None:
        lines += ["", "# Each run draws offsets uniform in ± these bounds from its seed (ten seeds, ten realisations)",
                  "[jitter]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in spec.jitter.model_dump(mode="json").items()]
    if spec.regions is not None:
        lines += ["", "# MEC regions along x, one arbiter each; plans within overlap_m of a boundary are handed over",
                  "[regions]"]
        lines += [f"{k} = {_toml_list(v) if isinstance(v, list) else _toml_value(v)}"
                  for k, v in spec.regions.model_dump(mode="json").items()]
    for v in spec.vehicles:
        if isinstance(v.goal, ReachLaneGoal):
            goal = f"move to lane {v.goal.target_lane(spec.road.lanes_count)}"
        elif isinstance(v.goal, KeepLaneGoal):
            goal = "keep lane"
        else:
            raise ValueError(f"vehicle {v.vehicle_id}: goal {v.goal.kind!r} is not one a generated scenario has")
        lines += ["", "[[vehicles]]", f"vehicle_id = {_toml_value(v.vehicle_id)}", f"lane = {v.lane}",
                  f"x_m = {_toml_value(v.x_m)}", f"speed_mps = {_toml_value(v.speed_mps)}",
                  f"goal = {_toml_value(goal)}"]
        if not v.connected:
            lines.append("connected = false")
    return "\n".join(lines) + "\n"
