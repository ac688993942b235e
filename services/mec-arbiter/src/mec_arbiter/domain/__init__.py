"""Pure arbitration core of the MEC (no I/O): the step desk, D, occupancy, validator, revision, latency, arbiter."""

from .active_plans import ActivePlans, Rejection
from .arbiter import Arbiter, NoRunError, Outcome
from .arbitration import ARBITER_REASONER, VALIDATOR_SUFFIX, Arbitration, arbitrate
from .context import ArbiterLimits, ArbitrationContext, StartState, start_state
from .desk import StepDesk
from .joint import JointPolicy, JointRevision, arbitrate_jointly, joint_search, yield_plans
from .latency import LATENCY_PROFILES, LatencyDraw, LatencyModel, LatencyParams, effective_step
from .occupancy import (
    ACCEL_LIMIT_MPS2,
    SPEED_TAU_S,
    Dynamics,
    Occupancy,
    OccupancySample,
    plan_occupancy,
    speed_profile,
    state_occupancy,
)
from .priority import in_priority_order, priority_key
from .reasoner import REASONERS, Proposal, Reasoner, RulesReasoner
from .replay import ReplayContext, redecide
from .revision import MAX_CANDIDATES, RevisionResult, UtilityWeights, revise
from .traffic import Conflict, Prediction, SafetyRules, Traffic
from .validator import active_plan_occupancy, build_traffic, check, predict_others, rules_of, validate

__all__ = [name for name in dir() if not name.startswith("_")]
