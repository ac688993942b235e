"""Lane geometry and the lane-change gap check shared by the planner and the Isolated Autonomy policy."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

from mindcavs_proto import BSM, LANE_CHANGE_S, VEHICLE_LENGTH_M, Observation, RoadSpec

# LANE_CHANGE_S (2.5 s per lane) and VEHICLE_LENGTH_M come from mindcavs_proto.dynamics, shared with the world and
# the arbiter's occupancy model, so plans, execution and validation agree; the rest of the agent imports them from here.
D_SAFE_M = 5.0  # [m] Euclidean centre distance below which a frame counts as a gap violation (paper §VII-C)


def turn_signal(lane: int, target_lane: int) -> int:
    """The turn signal of a vehicle in `lane` that wants `target_lane`: +1 toward higher lane numbers, -1, or 0."""
    return (target_lane > lane) - (target_lane < lane)


def signals_into(b: BSM, lanes: Iterable[int]) -> bool:
    """Whether `b` signals a change into one of `lanes` (the lane next to it on the side its signal shows)."""
    return b.turn_signal != 0 and b.lane + b.turn_signal in lanes


def row_lanes(road: RoadSpec) -> range:
    """Paper-numbered lanes that have a row in the scene grid: 1..lanes_count, plus the exit lane if any."""
    return range(1, (road.exit_lane or road.lanes_count) + 1)


def lane_centre_y_m(lane: int, road: RoadSpec) -> float:
    """Lateral position of a lane's centre line (Lane 1 at y = 0, y grows to the right)."""
    return (lane - 1) * road.lane_width_m


def lanes_occupied(y_m: float, width_m: float, reported_lane: int, road: RoadSpec) -> frozenset[int]:
    """Lanes a vehicle's body overlaps laterally, plus the lane it reports.

    A vehicle in the middle of a lane change overlaps both lanes; counting it in both is what keeps the
    governor and the gap check conservative while a neighbour is crossing.
    """
    return _lanes_occupied(y_m, width_m, reported_lane, road.lane_width_m, road.exit_lane or road.lanes_count)


# Every agent asks this of every BSM near it, each step, and many agents share a process (and a training loop
# shares all of them): the answer depends on these five numbers only, so it is kept.
@functools.lru_cache(maxsize=16_384)
def _lanes_occupied(y_m: float, width_m: float, reported_lane: int, lane_width_m: float,
                    last_lane: int) -> frozenset[int]:
    half_lane_m = lane_width_m / 2
    lo_m, hi_m = y_m - width_m / 2, y_m + width_m / 2
    lanes = {reported_lane}
    for lane in range(1, last_lane + 1):  # row_lanes
        centre_m = (lane - 1) * lane_width_m  # lane_centre_y_m
        if hi_m > centre_m - half_lane_m and lo_m < centre_m + half_lane_m:
            lanes.add(lane)
    return frozenset(lanes)


def bsm_lanes(bsm: BSM, road: RoadSpec) -> frozenset[int]:
    """Lanes a BSM's vehicle occupies (see `lanes_occupied`)."""
    return lanes_occupied(bsm.y_m, bsm.width_m, bsm.lane, road)


def ego_lanes(obs: Observation, road: RoadSpec, width_m: float = 2.0) -> frozenset[int]:
    """Lanes the ego vehicle occupies (its reported lane and any lane its body overlaps)."""
    return lanes_occupied(obs.y_m, width_m, obs.lane, road)


def valid_lane(lane: int, road: RoadSpec) -> bool:
    """Whether `lane` exists on the road at all (1..lanes_count, or the exit lane)."""
    return lane in row_lanes(road)


def exit_entry_window_m(road: RoadSpec, length_m: float = VEHICLE_LENGTH_M) -> tuple[float, float] | None:
    """Range of ego centre x in which a change into the exit lane may start and must have ended.

    The whole body must be beside the auxiliary lane: from start_x + length/2 to start_x + exit length - length/2.
    """
    if road.exit is None:
        return None
    return road.exit.start_x_m + length_m / 2, road.exit.start_x_m + road.exit.length_m - length_m / 2


def lane_available(lane: int, x_m: float, road: RoadSpec, length_m: float = VEHICLE_LENGTH_M) -> bool:
    """Whether a vehicle centred at `x_m` may steer into `lane` now (the exit lane only exists beside its extent)."""
    if not valid_lane(lane, road):
        return False
    if lane != road.exit_lane:
        return True
    window = exit_entry_window_m(road, length_m)
    assert window is not None
    return window[0] <= x_m <= window[1]


class Body(Protocol):
    """What the gap arithmetic needs of a vehicle: a BSM, or a predicted state."""

    @property
    def vehicle_id(self) -> str: ...
    @property
    def x_m(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def length_m(self) -> float: ...


@dataclass(frozen=True)
class PredictedBody:
    """A vehicle's predicted longitudinal state (e.g. a neighbour moved on at constant speed)."""

    vehicle_id: str
    x_m: float
    speed_mps: float
    length_m: float = VEHICLE_LENGTH_M


@dataclass(frozen=True)
class Neighbour:
    """Another vehicle relative to the ego: `dx_m` centre to centre (+ ahead), `gap_m` bumper to bumper."""

    vehicle_id: str
    dx_m: float
    gap_m: float
    speed_mps: float

    @property
    def ahead(self) -> bool:
        """Ahead of the ego (a vehicle exactly level counts as behind)."""
        return self.dx_m > 0


def relative(ego_x_m: float, ego_length_m: float, other: Body) -> Neighbour:
    """`other` as seen from an ego centred at `ego_x_m`; a negative gap means the bodies overlap longitudinally."""
    dx_m = other.x_m - ego_x_m
    return Neighbour(
        vehicle_id=other.vehicle_id,
        dx_m=dx_m,
        gap_m=abs(dx_m) - (ego_length_m + other.length_m) / 2,
        speed_mps=other.speed_mps,
    )


def vehicles_in_lanes(neighbours: Iterable[BSM], lanes: Iterable[int], road: RoadSpec) -> list[BSM]:
    """Neighbours occupying any of `lanes`, in input order."""
    wanted = frozenset(lanes)
    return [b for b in neighbours if bsm_lanes(b, road) & wanted]


def nearest_ahead(
    obs: Observation, lanes: Iterable[int], road: RoadSpec, ego_length_m: float = VEHICLE_LENGTH_M
) -> Neighbour | None:
    """Closest neighbour ahead (dx > 0) occupying any of `lanes`; ties broken by vehicle id."""
    ahead = [relative(obs.x_m, ego_length_m, b) for b in vehicles_in_lanes(obs.neighbours, lanes, road)]
    ahead = [n for n in ahead if n.ahead]
    return min(ahead, key=lambda n: (n.dx_m, n.vehicle_id), default=None)


def nearest_behind(
    obs: Observation, lanes: Iterable[int], road: RoadSpec, ego_length_m: float = VEHICLE_LENGTH_M
) -> Neighbour | None:
    """Closest neighbour behind or level (dx <= 0) occupying any of `lanes`; ties broken by vehicle id."""
    behind = [relative(obs.x_m, ego_length_m, b) for b in vehicles_in_lanes(obs.neighbours, lanes, road)]
    behind = [n for n in behind if not n.ahead]
    return min(behind, key=lambda n: (-n.dx_m, n.vehicle_id), default=None)


@dataclass(frozen=True)
class GapParams:
    """Thresholds of the local lane-change gap check.

    The required bumper gap is `min_gap_m + margin_m`, plus the distance the closing speed would eat during
    `closing_horizon_s` (the ego closing on the vehicle ahead, or the vehicle behind closing on the ego).
    """

    min_gap_m: float = 5.0
    margin_m: float = 5.0
    closing_horizon_s: float = LANE_CHANGE_S


DEFAULT_GAP = GapParams()


@dataclass(frozen=True)
class GapCheck:
    """Result of the gap check for one target lane: the nearest vehicles there and whether each gap suffices."""

    lane: int
    front: Neighbour | None
    rear: Neighbour | None
    front_ok: bool
    rear_ok: bool

    @property
    def ok(self) -> bool:
        """Both gaps suffice."""
        return self.front_ok and self.rear_ok


def required_front_gap_m(ego_speed_mps: float, front_speed_mps: float, params: GapParams) -> float:
    """Bumper gap needed to a vehicle ahead in the target lane."""
    closing_mps = max(0.0, ego_speed_mps - front_speed_mps)
    return params.min_gap_m + params.margin_m + closing_mps * params.closing_horizon_s


def required_rear_gap_m(ego_speed_mps: float, rear_speed_mps: float, params: GapParams) -> float:
    """Bumper gap needed to a vehicle behind in the target lane."""
    closing_mps = max(0.0, rear_speed_mps - ego_speed_mps)
    return params.min_gap_m + params.margin_m + closing_mps * params.closing_horizon_s


def gap_check_states(
    lane: int,
    ego_x_m: float,
    ego_speed_mps: float,
    others: Sequence[Body],
    params: GapParams = DEFAULT_GAP,
    ego_length_m: float = VEHICLE_LENGTH_M,
) -> GapCheck:
    """Gap check against `others`, which are taken to be in the target lane (used with predicted states too)."""
    rel = [relative(ego_x_m, ego_length_m, b) for b in others]
    front = min((n for n in rel if n.ahead), key=lambda n: (n.dx_m, n.vehicle_id), default=None)
    rear = min((n for n in rel if not n.ahead), key=lambda n: (-n.dx_m, n.vehicle_id), default=None)
    # Every vehicle in the lane must leave its required gap: a farther but faster one can be the binding one.
    front_ok = all(n.gap_m >= required_front_gap_m(ego_speed_mps, n.speed_mps, params) for n in rel if n.ahead)
    rear_ok = all(n.gap_m >= required_rear_gap_m(ego_speed_mps, n.speed_mps, params) for n in rel if not n.ahead)
    return GapCheck(lane=lane, front=front, rear=rear, front_ok=front_ok, rear_ok=rear_ok)


def check_lane_change(
    obs: Observation, lane: int, road: RoadSpec, params: GapParams = DEFAULT_GAP, ego_length_m: float = VEHICLE_LENGTH_M
) -> GapCheck:
    """Local gap check for a change into `lane`, on the perceived neighbours occupying that lane."""
    others = vehicles_in_lanes(obs.neighbours, (lane,), road)
    return gap_check_states(lane, obs.x_m, obs.speed_mps, others, params, ego_length_m)
