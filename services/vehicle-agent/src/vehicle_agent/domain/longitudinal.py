"""The car-following speed governor every mode uses, so that modes differ only in their lane decisions."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from mindcavs_proto import Observation, RoadSpec

from .lanes import Neighbour, ego_lanes, nearest_ahead


@dataclass(frozen=True)
class GovernorParams:
    """Constant-time-headway car following.

    The desired bumper gap to the leader is `min_gap_m + time_headway_s * ego speed`. A gap error is closed
    over `closing_time_s` (a gentle first-order approach, so a faster vehicle cutting in ahead causes mild
    easing rather than braking), and the speed is also capped so the ego could stop `min_gap_m` behind a
    leader that brakes at `comfort_decel_mps2` (the same deceleration for both).
    """

    time_headway_s: float = 1.5
    min_gap_m: float = 5.0
    closing_time_s: float = 4.0
    comfort_decel_mps2: float = 3.0


DEFAULT_GOVERNOR = GovernorParams()
# Under an approved plan: the arbiter's own headway (0.8 s) and, at least, the d_safe bumper gap that the lane-aware
# conflict metric counts. The plan's speed is what the arbiter validated against its prediction of the others; a
# leader that slows below that prediction (a vehicle without a plan is predicted at constant speed) is followed,
# gently, instead of being closed on until only the safety filter's net is left.
PLAN_GOVERNOR = GovernorParams(time_headway_s=0.8, min_gap_m=5.0)
# Fallback's "widen headway" (paper §IV-A): same law, a longer time gap.
FALLBACK_GOVERNOR = GovernorParams(time_headway_s=2.5)


def safe_speed(
    ego_speed_mps: float,
    leader: Neighbour | None,
    desired_speed_mps: float,
    *,
    speed_limit_mps: float,
    params: GovernorParams = DEFAULT_GOVERNOR,
) -> float:
    """Target speed that keeps the time headway to `leader`, never above `desired_speed_mps` or the limit.

    With no leader the answer is min(desired, limit). With one, it is the least of that, the gap-following
    speed `leader speed + (gap - desired gap) / closing_time_s` and the stopping-distance bound
    `sqrt(leader speed^2 + 2 b (gap - min_gap))`, floored at 0. Deterministic and stateless.
    """
    cap_mps = max(0.0, min(desired_speed_mps, speed_limit_mps))
    if leader is None:
        return cap_mps
    desired_gap_m = params.min_gap_m + params.time_headway_s * max(0.0, ego_speed_mps)
    follow_mps = leader.speed_mps + (leader.gap_m - desired_gap_m) / params.closing_time_s
    stop_mps = math.sqrt(
        max(0.0, leader.speed_mps**2 + 2 * params.comfort_decel_mps2 * (leader.gap_m - params.min_gap_m))
    )
    return max(0.0, min(cap_mps, follow_mps, stop_mps))


def governed_speed(
    obs: Observation,
    road: RoadSpec,
    desired_speed_mps: float,
    target_lane: int | None = None,
    *,
    extra_lanes: Iterable[int] = (),
    params: GovernorParams = DEFAULT_GOVERNOR,
) -> float:
    """`safe_speed` against the nearest vehicle ahead in the lanes the ego occupies, or targets, or `extra_lanes`."""
    lanes = set(ego_lanes(obs, road)) | set(extra_lanes)
    if target_lane is not None:
        lanes.add(target_lane)
    leader = nearest_ahead(obs, lanes, road)
    return safe_speed(obs.speed_mps, leader, desired_speed_mps, speed_limit_mps=road.speed_limit_mps, params=params)
