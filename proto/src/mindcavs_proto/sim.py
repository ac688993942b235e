"""Simulation-side messages: lockstep tick, control command, telemetry frame, run info and manifest."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .audit import ActivePlan
from .base import SCHEMA_VERSION, WireModel
from .dynamics import MAX_LATERAL_OFFSET_M
from .intent import DecisionKind, Directive
from .kinematics import BSM
from .scenario import ScenarioSpec

Mode = Literal["ia", "fcfs", "marl", "mind"]
VehicleStatus = Literal["cruising", "awaiting_approval", "executing", "fallback"]


def run_id(scenario_name: str, mode: str, seed: int) -> str:
    """Deterministic run id: the same scenario, mode and seed always name the same run."""
    return f"{scenario_name}-{mode}-s{seed}"


class RunInfo(WireModel):
    """Everything a service needs to take part in one run; carried by the run's first tick."""

    run_id: str
    scenario: ScenarioSpec
    mode: Mode
    seed: int


class Tick(WireModel):
    """Lockstep clock: the world state at `step`; every live agent answers with one Control for it.

    `requests_closed` lists the request ids that agents submitted during step - 1, so the arbiter
    knows the batch of that step is complete and can decide it in priority order.
    """

    schema_version: int = SCHEMA_VERSION
    run_id: str
    step: int = Field(ge=0)
    sim_time_s: float = Field(ge=0)
    bsms: tuple[BSM, ...]
    requests_closed: tuple[str, ...] = ()
    # With several MEC regions: the region each closed request went to (same order); omitted with one region.
    requests_closed_regions: tuple[str, ...] = Field(default=(), exclude_if=lambda value: not value)
    run: RunInfo | None = Field(default=None, description="Present on step 0 of every run")
    final: bool = Field(default=False, description="True on the last tick of a run; no control is expected")
    # The directives of the batch of step - 2 (decided on Tick(step - 1)); omitted when empty, so ticks of runs
    # without a joint revision keep their bytes.
    directives: tuple[Directive, ...] = Field(default=(), exclude_if=lambda value: not value)
    # A declared outage (the conductor's fault schedule, in sim time): the arbiter counts as unreachable at this
    # step. Agents send no request and expect no answer; the arbiter drops the batch this tick closes.
    arbiter_unreachable: bool = Field(default=False, exclude_if=lambda value: not value)


class BatchDecided(WireModel):
    """The arbiter decided the batch of `step` (on Tick(step + 1)): the directives it issued (often none)."""

    schema_version: int = SCHEMA_VERSION
    run_id: str
    mec_id: str
    step: int = Field(ge=0, description="The step the batch's requests were submitted at")
    directives: tuple[Directive, ...] = ()


class HandedPlan(WireModel):
    """One approved plan of D as handed to a neighbouring region's arbiter, with its last step in D."""

    active: ActivePlan
    end_step: int


class BoundaryPlans(WireModel):
    """A region's arbiter, after deciding the batch of `step`: every plan of its D that reaches a neighbour.

    Published every step (also when empty), so a neighbour knows the whole set as of `step`: a plan missing
    from it has ended or been replaced.
    """

    schema_version: int = SCHEMA_VERSION
    run_id: str
    mec_id: str
    region: str
    step: int = Field(ge=-1, description="The batches up to this step are decided (-1: none yet)")
    plans: tuple[HandedPlan, ...] = ()
    # Sent once by an arbiter that restarted, with the D it recovered: whatever it had not decided before it
    # died is lost, so the set stands for every step up to now (a neighbour waiting for one takes it).
    restarted: bool = Field(default=False, exclude_if=lambda value: not value)


class Control(WireModel):
    """A vehicle agent's command for one step: lane and speed targets for the low-level controllers."""

    schema_version: int = SCHEMA_VERSION
    run_id: str
    vehicle_id: str
    step: int = Field(ge=0)
    target_lane: int = Field(ge=1, description="Paper numbering: 1 = leftmost")
    target_speed_mps: float = Field(ge=0)
    status: VehicleStatus = "cruising"
    request_id: str | None = Field(default=None, description="Set when an intent request was sent this step")
    # With several MEC regions: the region whose arbiter the request went to; omitted otherwise.
    request_region: str | None = Field(default=None, exclude_if=lambda value: value is None)
    # Set (from its effective step on) while the vehicle executes a directive; omitted otherwise.
    directive_id: str | None = Field(default=None, exclude_if=lambda value: value is None)
    directive_complied: bool | None = Field(
        default=None, exclude_if=lambda value: value is None,
        description="False when the safety filter changed the directive's lane or speed this step",
    )
    # The turn signal the conductor shows in this vehicle's next BSM (omitted while off).
    turn_signal: int = Field(
        default=0, ge=-1, le=1, strict=True, exclude_if=lambda value: value == 0,
        description="+1: a change toward lane + 1 is wanted or due within a few seconds; -1 toward lane - 1; 0 off",
    )
    # Where in its lane the vehicle drives (omitted at 0, the lane centre): passing a vehicle one lane over, the two
    # move apart sideways so that their centres stay d_safe apart (docs/vehicle.md, "Lateral clearance").
    lateral_offset_m: float = Field(
        default=0.0, ge=-MAX_LATERAL_OFFSET_M, le=MAX_LATERAL_OFFSET_M, allow_inf_nan=False,
        exclude_if=lambda value: value == 0,
        description="[m] offset from the target lane's centre line, + toward lane + 1; the world clips it so the "
                    "body stays inside the lane",
    )


class VehicleTelemetry(WireModel):
    """One vehicle in a telemetry frame: the run contract's fields plus the agent's status in that step."""

    vehicle_id: str
    x_m: float
    y_m: float
    speed_mps: float
    lane: int
    heading_rad: float
    status: VehicleStatus | None = Field(default=None, description="From the vehicle's control for this step")
    # Both omitted at their defaults, so telemetry of all-connected, crash-free runs keeps its bytes.
    connected: bool = Field(
        default=True, exclude_if=lambda value: value is True,
        description="False: background traffic (highway-env IDM/MOBIL), no agent",
    )
    crashed: bool = Field(
        default=False, exclude_if=lambda value: value is False, description="highway-env's crash flag",
    )
    # Omitted unless the vehicle executes a directive (joint revision) in this step
    directive_id: str | None = Field(default=None, exclude_if=lambda value: value is None)
    directive_complied: bool | None = Field(
        default=None, exclude_if=lambda value: value is None,
        description="From its control: False when its safety filter changed the directive's lane or speed",
    )


class TelemetryFrame(WireModel):
    """One 0.1 s frame of `telemetry.jsonl`."""

    step: int
    sim_time_s: float
    vehicles: tuple[VehicleTelemetry, ...]


class RunManifest(WireModel):
    """What is needed to reproduce a run: scenario, mode, seed, versions and a hash of the config."""

    schema_version: int = SCHEMA_VERSION
    run_id: str
    scenario: str
    mode: Mode
    seed: int
    dt_s: float
    package_versions: dict[str, str]
    config_hash: str
    scenario_spec: ScenarioSpec
    fault: str = Field(
        default="", exclude_if=lambda value: not value,
        description="The declared fault plan in sim time (CONDUCTOR_FAULT), e.g. arbiter-down@20s:3s; omitted: none",
    )


class RunResult(WireModel):
    """A finished run's metrics, published by the conductor (the results.json entry as a message)."""

    schema_version: int = SCHEMA_VERSION
    run_id: str
    scenario: str
    mode: Mode
    seed: int
    completed: bool
    completion_time_s: float
    gap_violations: int
    unnecessary_braking: int
    unnecessary_braking_windowed: int
    min_pair_distance_m: float | None = None
    # Traffic metrics (docs/metrics.md); the defaults are what a run without them reads as
    goal_reach_rate: float = Field(default=1.0, ge=0, le=1, description="Share of target vehicles at their goal")
    mean_vehicle_completion_time_s: float = 0.0
    mean_speed_mps: float | None = Field(default=None, description="Over connected vehicles and frames")
    background_mean_speed_mps: float | None = None
    mean_delay_s: float | None = Field(default=None, description="Per connected vehicle, against free flow")
    standstill_vehicle_s: float = Field(default=0.0, ge=0, description="Connected vehicles under 2 m/s")
    crashed_vehicles: int = Field(default=0, ge=0, description="Vehicles with highway-env's crash flag set")
    lane_conflict_frames: int = Field(default=0, ge=0, description="Frames with a lane-aware conflict")
    decisions: dict[DecisionKind, int]
    failed_agents: tuple[str, ...] = ()
    steps: int


class ArbiterStatus(WireModel):
    """Answer of the arbiter's status queryable: decision counts for a run."""

    mec_id: str
    run_id: str | None
    decisions: dict[DecisionKind, int]
    active_plans: int
    refusals: dict[str, int] = Field(
        default_factory=dict, exclude_if=lambda value: not value,
        description="Inputs refused since the arbiter started, by reason (docs/security.md)",
    )
    # Signature checks of this MEC (acks): accepted and refusals by reason; omitted when it checks none.
    security: dict[str, int] = Field(default_factory=dict, exclude_if=lambda value: not value)
    # With several MEC regions: handed-over plans in D now, boundary sets received, waits that ran out.
    handover: dict[str, int] = Field(default_factory=dict, exclude_if=lambda value: not value)
