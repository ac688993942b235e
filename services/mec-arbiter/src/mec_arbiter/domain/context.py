"""What one arbitration decision is taken against: limits, road, latest BSMs, active plans and timing."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

from mindcavs_proto import (
    BSM,
    LANE_CHANGE_S,
    MAX_PLAN_PRIMITIVES,
    VEHICLE_LENGTH_M,
    ActivePlan,
    IntentRequest,
    Plan,
    RoadSpec,
)

from .occupancy import ACCEL_LIMIT_MPS2, SPEED_TAU_S, Dynamics, Occupancy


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
    # Same-lane following: centre distance >= vehicle length + min_headway_s * follower speed. A centre
    # distance of d_safe = 5 m between 5 m cars is a 0 m bumper gap; this keeps a time gap as well.
    min_headway_s: float = 0.8
    vehicle_length_m: float = VEHICLE_LENGTH_M
    # Model error budget added to the Euclidean and headway thresholds (lateral path, controller lag).
    position_margin_m: float = 0.5
    max_primitives: int = MAX_PLAN_PRIMITIVES
    # A revision (delay, gap-opening phase) may make the plan last this much longer than the intent's horizon.
    max_revision_extension_s: float = 10.0
    speed_tau_s: float = SPEED_TAU_S
    # A connected vehicle without a plan, one lane over and at least `side_follow_lead_m` behind the requester,
    # is predicted to stay behind it (its safety filter keeps a side row: it does not draw level with a
    # vehicle ahead in the next lane) while the requester drives at least `side_follow_min_share` of the
    # road's speed limit (the filter passes a vehicle under half its desired speed, which is at most the
    # limit). False: predicted at constant speed throughout.
    side_follow: bool = True
    side_follow_lead_m: float = 1.5
    side_follow_min_share: float = 0.55
    # The speed a revision has the requester hold to open or meet a gap is never below `revision_floor_share` of
    # its speed at the start: slower, it crawls (the cheapest way to meet a gap behind is to slow hard for a
    # short hold), and the traffic beside it, which drives about as fast as it did, passes it (the safety
    # filter passes a vehicle under half of what its own lane allows), so the validator's prediction of that
    # traffic would no longer hold. Yields are bounded by the JointPolicy instead. 0: no floor.
    revision_floor_share: float = 0.5

    def revision_floor_mps(self, speed_mps: float) -> float:
        """The lowest speed [m/s] a revision may have a vehicle that starts at `speed_mps` hold."""
        return max(0.0, self.revision_floor_share * speed_mps)

    def dynamics(self, lane_width_m: float) -> Dynamics:
        return Dynamics(
            accel_limit_mps2=self.accel_limit_mps2,
            speed_tau_s=self.speed_tau_s,
            lane_change_s=self.lane_change_s,
            lane_width_m=lane_width_m,
        )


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
    occupancy starts there. `revision_effective_step` is the same for a revised plan (PLAN has a longer
    modelled latency). `bsms` are the latest BSMs by vehicle id (the tick of `decided_step`).
    `allow_revision` is False in FCFS mode.
    """

    run_id: str
    road: RoadSpec
    dt_s: float
    decided_step: int
    effective_step: int
    bsms: Mapping[str, BSM] = field(default_factory=lambda: MappingProxyType({}))
    active_plans: tuple[ActivePlan, ...] = ()
    revision_effective_step: int | None = None
    allow_revision: bool = True
    # Occupancies of the plans in `active_plans`, by vehicle id, precomputed by the arbiter (a cache only).
    plan_occupancies: Mapping[str, Occupancy] = field(default_factory=lambda: MappingProxyType({}))
    # Other vehicles' predictions by vehicle id, kept by the arbiter for one tick (a cache only: an entry is
    # used only while the BSM, plan and plan occupancy it was made from are the very same objects).
    prediction_cache: dict | None = field(default=None, compare=False, repr=False)

    def at_effective_step(self, effective_step: int) -> ArbitrationContext:
        """The same context for a decision taking effect at another step (e.g. a PLAN's longer latency)."""
        return replace(self, effective_step=effective_step)

    def for_revision(self) -> ArbitrationContext:
        """The context a revised plan (PLAN) is validated against."""
        if self.revision_effective_step is None:
            return self
        return replace(self, effective_step=self.revision_effective_step)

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


def active_plan_from(request: IntentRequest, plan: Plan, context: ArbitrationContext) -> ActivePlan:
    """`plan` as D holds it for `request`'s vehicle: from its start state at the context's effective step."""
    start = start_state(request, context)
    return ActivePlan(
        vehicle_id=request.vehicle_id,
        request_id=request.request_id,
        plan=plan,
        start_step=start.step,
        start_sim_time_s=start.sim_time_s,
        start_x_m=start.x_m,
        start_lane=start.lane,
        start_speed_mps=start.speed_mps,
    )
