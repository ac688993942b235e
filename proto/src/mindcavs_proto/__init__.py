"""MIND-CAVs wire contract: every message type, key expressions, codec and small Zenoh glue."""

from .audit import (
    GENESIS_HASH,
    ActivePlan,
    AuditAck,
    AuditCheckpoint,
    AuditRecord,
    CanonicalFragments,
    DirectiveCause,
    ReplayContext,
    SeqRange,
    SignedAuditAck,
    SignedAuditRecord,
    SignedCheckpoint,
    canonical_bytes,
    compute_hash,
    seal,
    seal_encoded,
    signed_record_bytes,
)
from .base import SCHEMA_VERSION, WireModel
from .codec import DecodeError, decode, encode
from .dynamics import (
    LANE_CHANGE_S,
    LANE_CHANGE_X_LOSS_M2PS,
    LANE_CHANGE_X_LOSS_MAX_M,
    MAX_ACCEL_MPS2,
    MAX_LATERAL_OFFSET_M,
    VEHICLE_LENGTH_M,
    VEHICLE_WIDTH_M,
    lane_change_x_loss_m,
    lane_change_x_loss_scale_m2ps,
)
from .goals import Goal, GoalPhraseError, KeepLaneGoal, ReachLaneGoal, TakeExitGoal, parse_goal_phrase
from .intent import (
    MAX_PLAN_PRIMITIVES,
    AckDecision,
    Constraints,
    Decision,
    DecisionKind,
    Directive,
    ErrorReply,
    Intent,
    IntentRequest,
    Maneuver,
    NackDecision,
    Plan,
    PlanDecision,
    PlanPrimitive,
    PriorityClass,
    ValidatorVerdict,
    make_decision,
)
from .keys import Keys, handover_all_regions, handover_signer, last_chunk, region_mec_id, region_of
from .kinematics import BSM, Observation, SceneGrid
from .scenario import (
    ExitSpec,
    JitterSpec,
    RegionsSpec,
    RoadSpec,
    ScenarioError,
    ScenarioSpec,
    VehicleSpec,
    builtin_scenario_names,
    common_regions,
    load_scenario,
)
from .sim import (
    ArbiterStatus,
    BatchDecided,
    BoundaryPlans,
    Control,
    HandedPlan,
    Mode,
    RunInfo,
    RunManifest,
    RunResult,
    TelemetryFrame,
    Tick,
    VehicleStatus,
    VehicleTelemetry,
    run_id,
)

__all__ = [name for name in dir() if not name.startswith("_")]
