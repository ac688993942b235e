"""Scenario data model: the road, the vehicles, their goals and the metric thresholds of one experiment."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated

from pydantic import BeforeValidator, Field, ValidationError, model_validator

from .base import WireModel
from .goals import Goal, TakeExitGoal, coerce_goal
from .intent import PriorityClass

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
        return self

    def vehicle(self, vehicle_id: str) -> VehicleSpec:
        """The spec of one vehicle; KeyError if absent."""
        for v in self.vehicles:
            if v.vehicle_id == vehicle_id:
                return v
        raise KeyError(vehicle_id)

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
