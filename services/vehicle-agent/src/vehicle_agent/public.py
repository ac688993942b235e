"""What other packages may import from the vehicle agent (the MARL tools share its policy's encoding and network).

The agent's public module API: its perception, its safety filter and the MARL policy's actions, observation
encoding, network and controller. Everything else in `vehicle_agent` is the service's own and may change without
notice; services never import this (they talk over Zenoh), only tools of the `mindcavs` package do (see
docs/architecture.md).
"""

from .domain.perception import observe
from .domain.safety_filter import FilterParams, SafetyFilter
from .marl_policy import (
    ACTIONS,
    DECISION_STEPS,
    EGO_FEATURES,
    MAX_OTHERS,
    OBS_CLIP,
    OBS_SIZE,
    OTHER_FEATURES,
    SPEED_STEP_MPS,
    GoalTarget,
    ManeuverController,
    MarlPolicy,
    build_network,
    encode_observation,
    exit_window_m,
    load_network,
    sidecar_path,
)

__all__ = [
    "ACTIONS",
    "DECISION_STEPS",
    "EGO_FEATURES",
    "FilterParams",
    "MAX_OTHERS",
    "OBS_CLIP",
    "OBS_SIZE",
    "OTHER_FEATURES",
    "SPEED_STEP_MPS",
    "SafetyFilter",
    "GoalTarget",
    "ManeuverController",
    "MarlPolicy",
    "build_network",
    "encode_observation",
    "exit_window_m",
    "load_network",
    "observe",
    "sidecar_path",
]
