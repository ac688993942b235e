"""Scenario data model: the road, the vehicles, their goals and the metric thresholds of one experiment."""

from __future__ import annotations

import bisect
import math
import random
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

from pydantic import BeforeValidator, Field, ValidationError, model_validator

from .base import WireModel
from .goals import Goal, KeepLaneGoal, TakeExitGoal, coerce_goal
from .intent import PriorityClass
from .keys import Keys

SCENARIO_DIR = Path(__file__).parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario that cannot be found or does not validate; the message names the file and setting."""


class ExitSpec(WireModel):
    """An exit on the right: an auxiliary lane (numbered lanes_count + 1) beside the rightmost lane."""

    start_x_m: float = Field(gt=0, description="Where the auxiliary exit lane opens")
    length_m: float = Field(gt=0, description="How long the auxiliary lane runs beside the highway")


class RoadSpec(WireModel):
    """A straight multi-lane highway along +x; Lane 1 (leftmost) at y = 0, each next lane +lane_width_m."""

    lanes_count: int = Field(ge=1, le=8)
    lane_width_m: float = Field(default=4.0, gt=0)
    length_m: float = Field(default=1500.0, gt=0)
    speed_limit_mps: float = Field(default=50 / 3.6, gt=0)
    exit: ExitSpec | None = None

    @property
    def exit_lane(self) -> int | None:
        """Paper-numbered lane of the exit's auxiliary lane, if the road has an exit."""
        return self.lanes_count + 1 if self.exit else None


class VehicleSpec(WireModel):
    """One vehicle's initial state and goal."""

    vehicle_id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")
    lane: int = Field(ge=1, description="Initial lane, 1 = leftmost")
    x_m: float = Field(ge=0, description="Initial longitudinal position")
    speed_mps: float = Field(ge=0)
    goal: Annotated[Goal, BeforeValidator(coerce_goal)]
    priority_class: PriorityClass = "normal"
    # Omitted from serialised forms while true, so scenarios, manifests and config hashes of all-connected
    # traffic keep their bytes.
    connected: bool = Field(
        default=True,
        exclude_if=lambda value: value is True,
        description="False: background traffic, driven by highway-env's IDM/MOBIL model, with no agent",
    )


class JitterSpec(WireModel):
    """Per-run random offsets of every vehicle's initial state, drawn from the run seed (uniform in ±bound)."""

    position_m: float = Field(default=0.0, ge=0, description="Bound of the longitudinal offset")
    speed_mps: float = Field(default=0.0, ge=0, description="Bound of the initial-speed offset")


class RegionsSpec(WireModel):
    """The road split into MEC regions along x: region i covers [boundaries_m[i - 1], boundaries_m[i]).

    Each region has its own arbiter (its requests, decisions and batch notices under
    `mindcavs/@v1/<region>/arbiter/...`, its own audit chain). A vehicle asks the arbiter of the region its
    centre is in. Plans that reach within `overlap_m` of a neighbouring region are handed to that region's
    arbiter before the vehicle gets there, and a decision there is checked against them.
    """

    names: tuple[str, ...] = Field(min_length=2, description="Region names, in road order (key-expression chunks)")
    boundaries_m: tuple[float, ...] = Field(description="x of each boundary between consecutive regions, increasing")
    overlap_m: float = Field(default=100.0, ge=0, description="How far past a boundary a neighbour's plans are shared")

    @model_validator(mode="after")
    def _check(self) -> RegionsSpec:
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"region names must be unique, got {list(self.names)}")
        for name in self.names:
            Keys(name)  # ValueError naming it unless it is a valid key-expression chunk
        if len(self.boundaries_m) != len(self.names) - 1:
            raise ValueError(f"{len(self.names)} regions need {len(self.names) - 1} boundaries, "
                             f"got {len(self.boundaries_m)}")
        if any(b >= c for b, c in zip(self.boundaries_m, self.boundaries_m[1:], strict=False)):
            raise ValueError(f"region boundaries must increase, got {list(self.boundaries_m)}")
        return self

    def index_at(self, x_m: float) -> int:
        """The region whose interval holds `x_m` (the first below the first boundary, the last past the last)."""
        return bisect.bisect_right(self.boundaries_m, x_m)

    def name_at(self, x_m: float) -> str:
        return self.names[self.index_at(x_m)]

    def extent_m(self, index: int) -> tuple[float, float]:
        """[lo, hi) of region `index`; the first starts at -inf, the last ends at +inf."""
        lo = self.boundaries_m[index - 1] if index > 0 else -math.inf
        hi = self.boundaries_m[index] if index < len(self.boundaries_m) else math.inf
        return lo, hi

    def neighbours(self, index: int) -> tuple[int, ...]:
        return tuple(i for i in (index - 1, index + 1) if 0 <= i < len(self.names))

    def reaches(self, index: int, x_lo_m: float, x_hi_m: float, margin_m: float | None = None) -> bool:
        """Whether a plan spanning [x_lo_m, x_hi_m] comes within `margin_m` (default `overlap_m`) of region
        `index`."""
        lo, hi = self.extent_m(index)
        margin_m = self.overlap_m if margin_m is None else margin_m
        return x_hi_m >= lo - margin_m and x_lo_m < hi + margin_m


def common_regions(specs: Iterable[ScenarioSpec]) -> tuple[str, ...]:
    """The MEC region names the scenarios share (one arbiter each); () when they have none.

    Scenarios launched together share their arbiters, so they must agree: ValueError naming both otherwise.
    """
    found = {spec.regions.names if spec.regions is not None else () for spec in specs}
    if len(found) > 1:
        raise ValueError("scenarios launched together must have the same MEC regions ([regions] names), got "
                         + " and ".join(str(list(f)) for f in sorted(found)) + ": launch them separately")
    return next(iter(found), ())


# Salt of the jitter draws, so they never share a stream with another seeded source of the run.
_JITTER_SALT = "mindcavs-scenario-jitter"
_JITTER_DECIMALS = 4


class ScenarioSpec(WireModel):
    """A whole experiment scenario, loaded from a TOML data file."""

    name: str
    description: str = ""
    road: RoadSpec
    vehicles: tuple[VehicleSpec, ...] = Field(min_length=1)
    timeout_s: float = Field(gt=0, description="Completion time recorded when goals are not reached")
    dt_s: float = Field(default=0.1, gt=0, le=1.0)
    d_safe_m: float = Field(default=5.0, gt=0)
    d_conf_m: float = Field(default=50.0, gt=0)
    delta_b_kmh: float = Field(default=5.0, gt=0)
    braking_window_s: float = Field(default=1.0, gt=0)
    jitter: JitterSpec | None = Field(default=None, exclude_if=lambda value: value is None)
    # Omitted while true, so S1-S4 and every older scenario keep their bytes (manifests, config hashes).
    stop_at_goals: bool = Field(
        default=True,
        exclude_if=lambda value: value is True,
        description="True: the run ends at the first step where every goal holds (the paper's completion time); "
                    "false: it always lasts timeout_s, so modes are compared over the same horizon",
    )
    # One MEC region (the launcher's) when absent; omitted then, so one-region scenarios keep their bytes.
    regions: RegionsSpec | None = Field(default=None, exclude_if=lambda value: value is None)

    @model_validator(mode="after")
    def _check_consistency(self) -> ScenarioSpec:
        ids = [v.vehicle_id for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"vehicle ids must be unique, got {ids}")
        for v in self.vehicles:
            if v.lane > self.road.lanes_count:
                raise ValueError(f"vehicle {v.vehicle_id}: lane {v.lane} is outside 1..{self.road.lanes_count}")
            if isinstance(v.goal, TakeExitGoal) and self.road.exit is None:
                raise ValueError(f"vehicle {v.vehicle_id}: goal 'take_exit' needs a road with an exit")
            lane_goal = getattr(v.goal, "lane", None)
            if isinstance(lane_goal, int) and not 1 <= lane_goal <= self.road.lanes_count:
                raise ValueError(f"vehicle {v.vehicle_id}: goal lane {lane_goal} is outside 1..{self.road.lanes_count}")
            if not v.connected and not isinstance(v.goal, KeepLaneGoal):
                raise ValueError(
                    f"vehicle {v.vehicle_id}: a non-connected vehicle is driven by highway-env's IDM/MOBIL model "
                    f"and cannot pursue goal {v.goal.kind!r}; give it goal = \"keep lane\""
                )
        return self

    def realised(self, seed: int) -> ScenarioSpec:
        """The scenario as run with `seed`: the `[jitter]` offsets applied and the table dropped.

        Per vehicle in file order, a position offset then a speed offset, each uniform in ±bound, from a
        generator seeded with (salt, seed); positions and speeds are clipped at 0 and rounded to 0.1 mm(/s).
        Without a jitter table the scenario itself is returned, unchanged.
        """
        if self.jitter is None:
            return self
        rng = random.Random(f"{_JITTER_SALT}:{seed}")
        bound_x_m, bound_v_mps = self.jitter.position_m, self.jitter.speed_mps
        vehicles = []
        for v in self.vehicles:
            dx_m = rng.uniform(-bound_x_m, bound_x_m)
            dv_mps = rng.uniform(-bound_v_mps, bound_v_mps)
            vehicles.append(v.model_copy(update={
                "x_m": round(max(0.0, v.x_m + dx_m), _JITTER_DECIMALS) + 0.0,
                "speed_mps": round(max(0.0, v.speed_mps + dv_mps), _JITTER_DECIMALS) + 0.0,
            }))
        return self.model_copy(update={"vehicles": tuple(vehicles), "jitter": None})

    def vehicle(self, vehicle_id: str) -> VehicleSpec:
        """The spec of one vehicle; KeyError if absent."""
        for v in self.vehicles:
            if v.vehicle_id == vehicle_id:
                return v
        raise KeyError(vehicle_id)

    @property
    def connected_vehicle_ids(self) -> tuple[str, ...]:
        """Vehicles that run an agent (every vehicle not marked `connected = false`)."""
        return tuple(v.vehicle_id for v in self.vehicles if v.connected)

    @property
    def target_vehicle_ids(self) -> tuple[str, ...]:
        """Vehicles whose goal is more than keeping their lane (they decide completion time)."""
        return tuple(v.vehicle_id for v in self.vehicles if v.goal.kind != "keep_lane")


def builtin_scenario_names() -> list[str]:
    """Names of the scenarios shipped with the project (S1, S2, S3, ...)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> ScenarioSpec:
    """Load a shipped scenario by name ("S1") or any scenario TOML file by path.

    Raises ScenarioError with the file and the failing setting named.
    """
    path = Path(name_or_path)
    if not path.suffix:
        path = SCENARIO_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"scenario {str(name_or_path)!r} not found (built-in: {', '.join(builtin_scenario_names())}; "
            "or give a path to a .toml file)"
        )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    try:
        return ScenarioSpec.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(scenario)'}: {err['msg']}" for err in exc.errors()
        )
        raise ScenarioError(f"{path}: invalid scenario: {problems}") from None
