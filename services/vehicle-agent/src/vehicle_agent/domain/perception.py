"""Local perception: the ego's observation o = (pose, velocity, lane, compact scene) built from the step's BSMs."""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import numpy as np
from mindcavs_proto import BSM, Observation, RoadSpec, SceneGrid

from .lanes import bsm_lanes, row_lanes

CELL_LENGTH_M = 5.0  # [m] one vehicle length per grid cell
GRID_BEHIND_M = 50.0  # [m]
GRID_AHEAD_M = 50.0  # [m]
FREE, OCCUPIED, EGO = ".", "x", "E"
NO_SCENE = SceneGrid(cell_length_m=CELL_LENGTH_M, behind_m=0.0, ahead_m=0.0, rows=())  # observe(with_scene=False)


def scene_grid(
    ego: BSM,
    neighbours: Sequence[BSM],
    road: RoadSpec,
    cell_length_m: float = CELL_LENGTH_M,
    behind_m: float = GRID_BEHIND_M,
    ahead_m: float = GRID_AHEAD_M,
) -> SceneGrid:
    """Top-down occupancy around `ego`: one row per lane (row 0 = Lane 1, the exit lane last if the road has one).

    Cells are centred on the ego: cell i of a row is centred at dx = (i - n_behind) * cell_length_m with
    n_behind = round(behind_m / cell_length_m), so the ego sits in exactly one cell ('E') and the centres run
    from -behind_m to +ahead_m. A neighbour marks 'x' in every cell its body overlaps longitudinally, in every
    lane its body overlaps laterally (a vehicle mid lane change shows in both lanes). 'E' is never overwritten.
    """
    n_behind = round(behind_m / cell_length_m)
    n_ahead = round(ahead_m / cell_length_m)
    n_cells = n_behind + 1 + n_ahead
    lanes = row_lanes(road)
    rows = {lane: [FREE] * n_cells for lane in lanes}

    def cell_range(dx_m: float, length_m: float) -> range:
        # Cell i spans [(i - n_behind - 0.5) * L, (i - n_behind + 0.5) * L); half-open so that a body exactly
        # one cell long and aligned with the grid marks one cell, not two.
        lo = math.floor((dx_m - length_m / 2) / cell_length_m + 0.5 + 1e-9) + n_behind
        hi = math.ceil((dx_m + length_m / 2) / cell_length_m + 0.5 - 1e-9) + n_behind
        return range(max(lo, 0), min(hi, n_cells))

    for other in neighbours:
        for lane in bsm_lanes(other, road):
            if lane in rows:
                for i in cell_range(other.x_m - ego.x_m, other.length_m):
                    rows[lane][i] = OCCUPIED
    for lane in bsm_lanes(ego, road):
        if lane in rows:
            rows[lane][n_behind] = EGO
    return SceneGrid(
        cell_length_m=cell_length_m,
        behind_m=n_behind * cell_length_m,
        ahead_m=n_ahead * cell_length_m,
        rows=tuple("".join(rows[lane]) for lane in lanes),
    )


def observe(
    ego_id: str,
    bsms: Sequence[BSM],
    road: RoadSpec,
    step: int,
    sim_time_s: float,
    sensor_range_m: float = 100.0,
    *,
    with_scene: bool = True,
) -> Observation:
    """The ego's local observation at `step`: its pose, speed and lane, neighbours within range, and the grid.

    Neighbours are the other vehicles whose centre is within `sensor_range_m` (Euclidean) of the ego's, sorted
    by vehicle id so the observation does not depend on message order. Raises KeyError if `ego_id` has no BSM.
    `with_scene=False` leaves the grid without rows (`NO_SCENE`): for a caller that only runs the safety filter,
    which never reads it, at every 0.1 s step of a training loop.
    """
    ego = next((b for b in bsms if b.vehicle_id == ego_id), None)
    if ego is None:
        raise KeyError(ego_id)
    neighbours = tuple(
        sorted(
            (
                b
                for b in bsms
                if b.vehicle_id != ego_id and math.hypot(b.x_m - ego.x_m, b.y_m - ego.y_m) <= sensor_range_m
            ),
            key=lambda b: b.vehicle_id,
        )
    )
    return Observation(
        vehicle_id=ego_id,
        step=step,
        sim_time_s=sim_time_s,
        x_m=ego.x_m,
        y_m=ego.y_m,
        heading_rad=ego.heading_rad,
        speed_mps=ego.speed_mps,
        lane=ego.lane,
        scene=scene_grid(ego, neighbours, road) if with_scene else NO_SCENE,
        neighbours=neighbours,
    )


def perception_rng(run_seed: int, vehicle_id: str) -> np.random.Generator:
    """The per-run, per-vehicle generator of perception noise: seeded from the run seed only."""
    return np.random.default_rng([run_seed, zlib.crc32(vehicle_id.encode("utf-8"))])


def perceive(
    ego_id: str, bsms: Sequence[BSM], rng: np.random.Generator, *, x_sigma_m: float, speed_sigma_mps: float
) -> tuple[BSM, ...]:
    """Other vehicles' states as this vehicle perceives them: Gaussian noise on position along the road and speed.

    The ego's own state is exact (odometry); lanes stay exact (lane assignment is discrete). Draws happen in
    vehicle-id order, two per other vehicle per step, so the noise depends only on the seed and the step.
    """
    perceived = []
    for b in sorted(bsms, key=lambda b: b.vehicle_id):
        if b.vehicle_id == ego_id or (x_sigma_m <= 0 and speed_sigma_mps <= 0):
            perceived.append(b)
            continue
        dx, dv = rng.normal(0.0, 1.0, size=2)
        perceived.append(b.model_copy(update={
            "x_m": round(b.x_m + x_sigma_m * float(dx), 4),
            "speed_mps": round(max(0.0, b.speed_mps + speed_sigma_mps * float(dv)), 4),
        }))
    return tuple(perceived)
