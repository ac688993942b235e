"""What one arbitration decision is taken against: limits, road, latest BSMs, active plans and timing."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

from mindcavs_proto import BSM, ActivePlan, IntentRequest, RoadSpec

from .occupancy import ACCEL_LIMIT_MPS2, LANE_CHANGE_S


@dataclass(frozen=True)
class ArbiterLimits:
    """Safety envelope and sanity bounds the validator enforces (the paper's d_safe, a_max, ...)."""

    d_safe_m: float = 5.0
    accel_limit_mps2: float = ACCEL_LIMIT_MPS2
    max_horizon_s: float = 120.0
    lane_change_s: float = LANE_CHANGE_S
    # Plans are built from the vehicle's (noisy) observation, the check starts from the BSM at the
    # effective step: this slack keeps a sensor-noise-sized speed mismatch from failing feasibility.
    speed_tolerance_mps: float = 0.25


@dataclass(frozen=True)
class StartState:
    """Where a vehicle is predicted to be when a decision takes effect."""

    step: int
    sim_time_s: float
    x_m: float
    lane: int
    speed_mps: float


@dataclass(frozen=True)
class ArbitrationContext:
    """Inputs besides the request: the run, road, latest world state, D, and when a decision would apply.

    `effective_step` is the step from which an approval would be executed; the requested plan's
    occupancy starts there. `bsms` are the latest BSMs by vehicle id (the tick of `decided_step`).
    """

    run_id: str
    road: RoadSpec
    dt_s: float
    decided_step: int
    effective_step: int
    bsms: Mapping[str, BSM] = field(default_factory=lambda: MappingProxyType({}))
    active_plans: tuple[ActivePlan, ...] = ()

    def at_effective_step(self, effective_step: int) -> ArbitrationContext:
        """The same context for a decision taking effect at another step (e.g. a PLAN's longer latency)."""
        return replace(self, effective_step=effective_step)

    def active_plan_of(self, vehicle_id: str) -> ActivePlan | None:
        for active in self.active_plans:
            if active.vehicle_id == vehicle_id:
                return active
        return None

    @property
    def valid_lanes(self) -> range:
        """Paper-numbered lanes a plan may use: 1..lanes_count, plus the exit lane when the road has one."""
        return range(1, (self.road.exit_lane or self.road.lanes_count) + 1)


def start_state(request: IntentRequest, context: ArbitrationContext) -> StartState:
    """The requester's state at the effective step: its latest BSM (else its observation) at constant speed.

    The vehicle keeps its current plan until the decision applies; over the ~0.3-0.7 s of modelled
    latency constant speed in the current lane is the approximation the validator starts from.
    """
    bsm = context.bsms.get(request.vehicle_id)
    source = bsm if bsm is not None else request.observation
    t_s = context.effective_step * context.dt_s
    return StartState(
        step=context.effective_step,
        sim_time_s=t_s,
        x_m=source.x_m + source.speed_mps * (t_s - source.sim_time_s),
        lane=source.lane,
        speed_mps=source.speed_mps,
    )
