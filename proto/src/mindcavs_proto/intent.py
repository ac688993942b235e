"""Intent, plan, request and decision types of the vehicle <-> MEC negotiation (paper §III, §V)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field

from .base import SCHEMA_VERSION, WireModel
from .goals import Goal, coerce_goal
from .kinematics import Observation
from .security import Envelope

PriorityClass = Literal["normal", "emergency"]
Maneuver = Literal[
    "keep_lane",
    "lane_change_left",
    "lane_change_right",
    "multi_lane_change",
    "take_exit",
    "adjust_speed",
    "yield",
]
MAX_PLAN_PRIMITIVES = 16


class Constraints(WireModel):
    """Safety constraints C of an intent: what the vehicle promises to respect while executing."""

    min_gap_m: float = Field(default=5.0, gt=0)
    max_accel_mps2: float = Field(default=3.0, gt=0)
    max_decel_mps2: float = Field(default=6.0, gt=0)
    max_speed_mps: float = Field(default=50 / 3.6, gt=0)
    deadline_s: float | None = Field(default=None, gt=0)


class Intent(WireModel):
    """I = <goal, maneuver, horizon, constraints> plus the priority class used by arbitration."""

    goal: Annotated[Goal, BeforeValidator(coerce_goal)]
    maneuver: Maneuver
    horizon_s: float = Field(gt=0)
    constraints: Constraints = Constraints()
    priority_class: PriorityClass = "normal"


class PlanPrimitive(WireModel):
    """One maneuver primitive: drive towards `target_lane` at `speed_mps`, for `hold_s` seconds."""

    target_lane: int = Field(ge=1, description="Paper numbering: 1 = leftmost; lanes_count + 1 = exit ramp")
    speed_mps: float = Field(ge=0)
    hold_s: float = Field(gt=0)


class Plan(WireModel):
    """P: a finite sequence of primitives, executed in order from the step the approval takes effect."""

    primitives: tuple[PlanPrimitive, ...] = Field(min_length=1, max_length=MAX_PLAN_PRIMITIVES)

    @property
    def duration_s(self) -> float:
        """Total time the plan covers."""
        return sum(p.hold_s for p in self.primitives)


class IntentRequest(WireModel):
    """(I, P, o): what a vehicle sends to the MEC arbiter's queryable."""

    schema_version: int = SCHEMA_VERSION
    request_id: str
    run_id: str
    vehicle_id: str
    step: int = Field(ge=0, description="Step at which the request was submitted")
    sim_time_s: float = Field(ge=0, description="Submission time in simulation time")
    intent: Intent
    plan: Plan
    observation: Observation


class ValidatorVerdict(WireModel):
    """The deterministic validator's answer: ok, or the reasons it refused."""

    ok: bool
    reasons: tuple[str, ...] = ()
    conflicts_with: tuple[str, ...] = Field(default=(), description="Vehicle ids whose plans or states conflict")


class Directive(WireModel):
    """A yield the arbiter asked of a vehicle that did not ask (joint revision), so that a requester gets a gap.

    The yielding vehicle executes `approved_plan` from `effective_step` like an approved PLAN (through its
    safety filter); the conductor lists the directive in the tick of the step after its batch was decided.
    """

    directive_id: str
    run_id: str
    vehicle_id: str = Field(description="The yielding vehicle")
    caused_by_request_id: str
    caused_by_vehicle_id: str
    approved_plan: Plan
    decided_step: int = Field(ge=0)
    effective_step: int = Field(ge=0)
    rationale: str


class _DecisionBase(WireModel):
    schema_version: int = SCHEMA_VERSION
    request_id: str
    run_id: str
    vehicle_id: str
    mec_id: str
    decided_step: int = Field(ge=0, description="Step at which the arbiter decided")
    effective_step: int = Field(ge=0, description="Step from which the vehicle applies the decision (modelled latency)")
    modelled_latency_s: float = Field(ge=0)
    rationale: str
    reasoner: str
    verdict: ValidatorVerdict
    # Omitted when empty, so decisions without a joint revision keep their bytes.
    directive_ids: tuple[str, ...] = Field(
        default=(), exclude_if=lambda value: not value,
        description="Directives issued to other vehicles with this decision (joint revision)",
    )


class AckDecision(_DecisionBase):
    """The plan is approved as proposed."""

    kind: Literal["ACK"] = "ACK"
    approved_plan: Plan


class PlanDecision(_DecisionBase):
    """A revised plan is approved instead of the proposed one."""

    kind: Literal["PLAN"] = "PLAN"
    approved_plan: Plan


class NackDecision(_DecisionBase):
    """The request is rejected; the vehicle keeps its previous plan and may retry."""

    kind: Literal["NACK"] = "NACK"
    approved_plan: None = None


Decision = Annotated[AckDecision | PlanDecision | NackDecision, Field(discriminator="kind")]
DecisionKind = Literal["ACK", "PLAN", "NACK"]


def make_decision(
    *, kind: DecisionKind, approved_plan: Plan | None = None, **fields: Any
) -> AckDecision | PlanDecision | NackDecision:
    """The Decision of `kind` (ACK and PLAN carry `approved_plan`, NACK none): the one place that picks the class."""
    if kind == "ACK":
        return AckDecision(approved_plan=approved_plan, **fields)
    if kind == "PLAN":
        return PlanDecision(approved_plan=approved_plan, **fields)
    if approved_plan is not None:
        raise ValueError("a NACK approves no plan")
    return NackDecision(**fields)


class ErrorReply(WireModel):
    """Sent with `reply_err` when a request is not decided: unreadable, of an unknown run, or refused by admission."""

    schema_version: int = SCHEMA_VERSION
    code: Literal["malformed_request", "internal_error", "unknown_run", "refused"]
    message: str
    envelope: Envelope | None = Field(
        default=None, description="The MEC's signature over this reply without its envelope (`reply_err` carries no "
        "attachment); absent when the MEC signs nothing"
    )

    def unsigned(self) -> ErrorReply:
        """The reply as its MEC signed it: without the envelope."""
        return self.model_copy(update={"envelope": None})
