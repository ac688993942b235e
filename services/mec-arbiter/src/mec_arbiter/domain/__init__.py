"""Pure arbitration core of the MEC (no Zenoh): occupancy, validator, priority, latency, D, reasoners, arbiter."""

from .arbiter import VALIDATOR_SUFFIX, Arbiter, NoRunError
from .context import ArbiterLimits, ArbitrationContext, StartState, start_state
from .database import ActivePlanDB, Rejection
from .latency import LatencyDraw, LatencyModel, LatencyParams, effective_step
from .occupancy import (
    ACCEL_LIMIT_MPS2,
    LANE_CHANGE_S,
    Conflict,
    Occupancy,
    OccupancySample,
    first_conflict,
    plan_occupancy,
    state_occupancy,
)
from .priority import in_priority_order, priority_key
from .reasoner import Proposal, Reasoner, RulesReasoner, make_reasoner
from .validator import Prediction, active_plan_occupancy, predict_others, validate

__all__ = [
    "ACCEL_LIMIT_MPS2",
    "ActivePlanDB",
    "Arbiter",
    "ArbiterLimits",
    "ArbitrationContext",
    "Conflict",
    "LANE_CHANGE_S",
    "LatencyDraw",
    "LatencyModel",
    "LatencyParams",
    "NoRunError",
    "Occupancy",
    "OccupancySample",
    "Prediction",
    "Proposal",
    "Reasoner",
    "Rejection",
    "RulesReasoner",
    "StartState",
    "VALIDATOR_SUFFIX",
    "active_plan_occupancy",
    "effective_step",
    "first_conflict",
    "in_priority_order",
    "make_reasoner",
    "plan_occupancy",
    "predict_others",
    "priority_key",
    "start_state",
    "state_occupancy",
    "validate",
]
