"""Pure geometry of a recording: road lines, vehicle outlines, and plans as predicted occupancy paths (no rerun)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from mindcavs_proto import LANE_CHANGE_S, MAX_ACCEL_MPS2, VEHICLE_LENGTH_M, VEHICLE_WIDTH_M, Plan, RegionsSpec, RoadSpec

DASH_M = 3.0  # [m] painted length of a dashed lane line
GAP_M = 6.0  # [m] gap between two dashes of a lane line
PLAN_DASH_M = 2.0  # [m] dash of a proposed plan's path
PLAN_GAP_M = 1.5  # [m] gap of a proposed plan's path
LANE_LABEL_EVERY_M = 100.0  # [m] spacing of the "Lane n" labels along the road

Point = tuple[float, float]
Strip = list[Point]


def lane_center_y(lane: int, road: RoadSpec) -> float:
    """Lateral position [m] of a lane's centre: Lane 1 (leftmost) at y = 0, each next lane `lane_width_m` further."""
    return (lane - 1) * road.lane_width_m


@dataclass(frozen=True)
class RoadLines:
    """Static road drawing: solid edges, dashed lane separators, exit lane lines and lane-number anchors."""

    edges: list[Strip]
    separators: list[Strip]
    exit_lines: list[Strip]
    label_positions: list[Point]
    labels: list[str]
    exit_label_position: Point | None


def dashed(start: Point, end: Point, dash_m: float, gap_m: float) -> list[Strip]:
    """A straight line from `start` to `end` as dashes of `dash_m` separated by `gap_m`."""
    (x0, y0), (x1, y1) = start, end
    length = math.hypot(x1 - x0, y1 - y0)
    if length == 0:
        return []
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    strips = []
    s = 0.0
    while s < length:
        e = min(s + dash_m, length)
        strips.append([(x0 + ux * s, y0 + uy * s), (x0 + ux * e, y0 + uy * e)])
        s += dash_m + gap_m
    return strips


@dataclass(frozen=True)
class RegionLines:
    """MEC region boundaries across the road (solid) and their overlap edges (thin), with a label per region."""

    boundaries: list[list[tuple[float, float]]]
    overlap_edges: list[list[tuple[float, float]]]
    label_positions: list[tuple[float, float]]
    labels: list[str]


def region_lines(road: RoadSpec, regions: RegionsSpec) -> RegionLines:
    """Where the road's MEC regions meet: a line across every lane at each boundary, thin lines `overlap_m` to
    either side (how far plans are handed over), and "MEC region <name>" just inside each region's start."""
    top, bottom = -road.lane_width_m / 2, (road.lanes_count + (1 if road.exit else 0) - 0.5) * road.lane_width_m
    boundaries = [[(x, top), (x, bottom)] for x in regions.boundaries_m]
    edges = [[(x + d, top), (x + d, bottom)] for x in regions.boundaries_m for d in (-regions.overlap_m,
                                                                                   regions.overlap_m)]
    starts = [0.0, *regions.boundaries_m]
    label_y = top - road.lane_width_m / 2
    return RegionLines(boundaries, edges, [(x + 5.0, label_y) for x in starts],
                       [f"MEC region {name}" for name in regions.names])


def road_lines(road: RoadSpec) -> RoadLines:
    """Lane lines of a straight road along +x, in paper numbering (Lane 1 at y = 0), with the exit lane if any."""
    w, length = road.lane_width_m, road.length_m
    top, bottom = -w / 2, (road.lanes_count - 0.5) * w
    edges: list[Strip] = [[(0.0, top), (length, top)]]
    separators: list[Strip] = []
    for i in range(1, road.lanes_count):
        separators += dashed((0.0, top + i * w), (length, top + i * w), DASH_M, GAP_M)
    exit_lines: list[Strip] = []
    exit_label = None
    if road.exit is None:
        edges.append([(0.0, bottom), (length, bottom)])
    else:
        x0 = road.exit.start_x_m
        x1 = min(road.exit.start_x_m + road.exit.length_m, length)
        outer = bottom + w
        # The rightmost lane's edge stops where the exit lane opens and resumes where it ends.
        edges.append([(0.0, bottom), (x0, bottom)])
        edges.append([(x1, bottom), (length, bottom)])
        # Exit lane: a taper in, the outer edge, then the ramp leaving to the right at its end.
        taper = min(30.0, road.exit.length_m / 4)
        exit_lines.append([(x0, bottom), (x0 + taper, outer), (x1, outer), (x1 + taper, outer + w)])
        exit_lines += dashed((x0 + taper, bottom), (x1, bottom), DASH_M, GAP_M)
        exit_lines.append([(x1, bottom), (x1 + taper, bottom + w)])
        exit_label = ((x0 + x1) / 2, lane_center_y(road.lanes_count + 1, road))
    positions, labels = [], []
    x = 0.0
    while x <= length:
        for lane in range(1, road.lanes_count + 1):
            positions.append((x + 5.0, lane_center_y(lane, road)))
            labels.append(f"Lane {lane}")
        x += LANE_LABEL_EVERY_M
    return RoadLines(edges, separators, exit_lines, positions, labels, exit_label)


def vehicle_outline(
    x_m: float, y_m: float, heading_rad: float, length_m: float = VEHICLE_LENGTH_M, width_m: float = VEHICLE_WIDTH_M
) -> Strip:
    """Closed rectangle (5 points) of a vehicle centred at (x, y) and rotated by its heading."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    hl, hw = length_m / 2, width_m / 2
    corners = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw), (hl, hw)]
    return [(x_m + c * dx - s * dy, y_m + s * dx + c * dy) for dx, dy in corners]


@dataclass(frozen=True)
class PlanPath:
    """Predicted centre positions of a vehicle executing a plan, one sample per `dt_s` from `t0_s`."""

    t0_s: float
    dt_s: float
    x_m: np.ndarray
    y_m: np.ndarray

    @property
    def end_time_s(self) -> float:
        return self.t0_s + (len(self.x_m) - 1) * self.dt_s

    def points(self) -> Strip:
        return [(float(x), float(y)) for x, y in zip(self.x_m, self.y_m, strict=True)]

    def dashes(self, dash_m: float = PLAN_DASH_M, gap_m: float = PLAN_GAP_M) -> list[Strip]:
        """The path cut into dashes by arc length (how a proposed, not yet approved, plan is drawn)."""
        pts = np.column_stack([self.x_m, self.y_m])
        if len(pts) < 2:
            return [self.points()]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        on = (arc % (dash_m + gap_m)) < dash_m
        strips: list[Strip] = []
        current: Strip = []
        for (x, y), keep in zip(pts, on, strict=True):
            if keep:
                current.append((float(x), float(y)))
            elif current:
                strips.append(current)
                current = []
        if current:
            strips.append(current)
        # A single point draws nothing; stretch it to the next sample so every dash is visible.
        return [s if len(s) > 1 else [s[0], (s[0][0] + 0.5, s[0][1])] for s in strips]


def plan_path(
    plan: Plan,
    *,
    start_time_s: float,
    start_x_m: float,
    start_lane: int,
    start_speed_mps: float,
    road: RoadSpec,
    dt_s: float,
    begin_time_s: float | None = None,
    accel_mps2: float = MAX_ACCEL_MPS2,
    lane_change_s: float = LANE_CHANGE_S,
) -> PlanPath:
    """Where the vehicle's centre is predicted to be while it executes `plan` (constant-acceleration kinematics).

    From `start_time_s` the vehicle keeps its lane and speed until `begin_time_s` (the step an approval
    takes effect; default: at once). Then each primitive runs for `hold_s`: speed moves toward the
    primitive's `speed_mps` at `accel_mps2`, and a new `target_lane` starts a lane change that moves the
    centre linearly across, one lane at a time, `lane_change_s` per lane. Lane changes are sequential;
    the path lasts until the plan's end or the last lane change's end, whichever is later.
    """
    begin = start_time_s if begin_time_s is None else max(begin_time_s, start_time_s)
    n_wait = int(round((begin - start_time_s) / dt_s + 1e-9))
    lane_steps = max(1, int(round(lane_change_s / dt_s + 1e-9)))
    bounds = np.cumsum([max(1, int(round(p.hold_s / dt_s + 1e-9))) for p in plan.primitives])
    starts = np.concatenate([[0], bounds[:-1]]).astype(int)

    # Lateral: a queue of single-lane moves (from, to, first step), each lane_steps long.
    moves: list[tuple[int, int, int]] = []
    heading_lane, free_at = start_lane, 0
    for primitive, first in zip(plan.primitives, starts, strict=True):
        while primitive.target_lane != heading_lane:
            nxt = heading_lane + (1 if primitive.target_lane > heading_lane else -1)
            begin_step = max(int(first), free_at)
            moves.append((heading_lane, nxt, begin_step))
            heading_lane, free_at = nxt, begin_step + lane_steps
    n_plan = max(int(bounds[-1]), free_at)

    y = np.full(n_plan + 1, lane_center_y(start_lane, road))
    for from_lane, to_lane, first in moves:
        y0, y1 = lane_center_y(from_lane, road), lane_center_y(to_lane, road)
        k = np.arange(first, n_plan + 1)
        frac = np.clip((k - first) / lane_steps, 0.0, 1.0)
        y[first:] = y0 + (y1 - y0) * frac

    v = np.empty(n_plan + 1)
    v[0] = start_speed_mps
    ends = np.append(bounds[:-1], n_plan).astype(int)
    dv = accel_mps2 * dt_s
    for primitive, first, end in zip(plan.primitives, starts, ends, strict=True):
        if end <= first:
            continue
        delta = primitive.speed_mps - v[first]
        ramp = np.minimum(dv * np.arange(1, end - first + 1), abs(delta))
        v[first + 1 : end + 1] = v[first] + np.copysign(ramp, delta)
    x_begin = start_x_m + start_speed_mps * n_wait * dt_s
    x = x_begin + np.concatenate([[0.0], np.cumsum(0.5 * (v[:-1] + v[1:]) * dt_s)])

    # The wait before the plan starts: straight on at the start speed in the start lane.
    wait_x = start_x_m + start_speed_mps * dt_s * np.arange(n_wait)
    wait_y = np.full(n_wait, lane_center_y(start_lane, road))
    return PlanPath(
        t0_s=start_time_s, dt_s=dt_s, x_m=np.concatenate([wait_x, x]), y_m=np.concatenate([wait_y, y])
    )


def min_pair_distance(positions: Sequence[Point]) -> float | None:
    """Smallest Euclidean distance [m] between two vehicle centres; None with fewer than two vehicles."""
    if len(positions) < 2:
        return None
    p = np.asarray(positions, dtype=float)
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    np.fill_diagonal(d, np.inf)
    return float(d.min())
