"""What other packages may import from the conductor (the MARL tools train and evaluate in its world, in-process).

The conductor's public module API: the world, the goal checks and the metrics of its pure core. Everything
else in `sim_conductor` is the service's own and may change without notice; services never import this (they
talk over Zenoh), only tools of the `mindcavs` package do (see docs/architecture.md).
"""

from .domain.faults import FaultSpecError, parse_faults
from .domain.goals import all_goals_satisfied, vehicle_goal_satisfied
from .domain.metrics import RunMetrics, compute_metrics, summarize
from .domain.world import World, frame_from_bsms

__all__ = [
    "FaultSpecError",
    "parse_faults",
    "RunMetrics",
    "World",
    "all_goals_satisfied",
    "compute_metrics",
    "frame_from_bsms",
    "summarize",
    "vehicle_goal_satisfied",
]
