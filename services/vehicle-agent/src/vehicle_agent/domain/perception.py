"""Local perception: the ego's observation o = (pose, velocity, lane, compact scene) built from the step's BSMs."""

from __future__ import annotations

import bisect
import math
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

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
    ego_id: str,
    bsms: Sequence[BSM],
    rng: np.random.Generator,
    *,
    x_sigma_m: float,
    speed_sigma_mps: float,
    within_m: float | None = None,
) -> tuple[BSM, ...]:
    """Other vehicles' states as this vehicle perceives them: Gaussian noise on position along the road and speed.

    The ego's own state is exact (odometry); lanes stay exact (lane assignment is discrete). Draws happen in
    vehicle-id order, two per other vehicle per step, so the noise depends only on the seed and the step.
    Returned in vehicle-id order. With `within_m`, only the ego and the vehicles whose perceived centre lies
    within `within_m` of the ego's are returned (what `observe` keeps at that sensor range), and only those are
    copied: the noise is still drawn for every other vehicle, so the generator and the returned states are
    exactly those of the whole list. That keeps a step O(fleet) in cheap array work per vehicle, not O(fleet)
    model copies.
    """
    fleet = _fleet_of(bsms)
    ordered = fleet.ordered
    ego_at = fleet.first_index.get(ego_id)
    single_ego = ego_at is not None and fleet.count[ego_id] == 1
    if single_ego:
        others = ordered[:ego_at] + ordered[ego_at + 1:]
    else:
        others = tuple(b for b in ordered if b.vehicle_id != ego_id)
    noisy = x_sigma_m > 0 or speed_sigma_mps > 0
    # One call draws what one size-2 call per vehicle would, in the same order (numpy fills row by row).
    draws = rng.normal(0.0, 1.0, size=(len(others), 2)) if noisy else None
    if within_m is None or ego_at is None:
        keep = range(len(others))
    else:
        ego = ordered[ego_at]
        if single_ego:
            xs = np.delete(fleet.x_m, ego_at)
            ys = np.delete(fleet.y_m, ego_at)
        else:
            xs = np.fromiter((b.x_m for b in others), dtype=np.float64, count=len(others))
            ys = np.fromiter((b.y_m for b in others), dtype=np.float64, count=len(others))
        if draws is not None:
            xs = xs + x_sigma_m * draws[:, 0]
        # Rounding to 0.1 mm and numpy's hypot move a distance by far less than the slack; `observe` then
        # applies the exact test to the exact copies.
        keep = np.flatnonzero(np.hypot(xs - ego.x_m, ys - ego.y_m) <= within_m + _RANGE_SLACK_M).tolist()
    perceived = []
    for j in keep:
        b = others[j]
        if draws is None:
            perceived.append(b)
            continue
        dx, dv = float(draws[j, 0]), float(draws[j, 1])
        perceived.append(b.model_copy(update={
            "x_m": round(b.x_m + x_sigma_m * dx, 4),
            "speed_mps": round(max(0.0, b.speed_mps + speed_sigma_mps * dv), 4),
        }))
    if not single_ego:  # no ego, or several entries under its id: put them back where they were
        other_at = [i for i, b in enumerate(ordered) if b.vehicle_id != ego_id]
        kept_at = {other_at[j] for j in keep}
        seen = iter(perceived)
        return tuple(b if b.vehicle_id == ego_id else next(seen) for i, b in enumerate(ordered)
                     if b.vehicle_id == ego_id or i in kept_at)
    # `others` is `ordered` without the ego at `ego_at`, and `keep` ascends: the ego goes back between them.
    cut = bisect.bisect_left(keep, ego_at)
    return (*perceived[:cut], ordered[ego_at], *perceived[cut:])


_RANGE_SLACK_M = 0.01  # [m] see perceive(within_m=...)


@dataclass(frozen=True)
class _Fleet:
    """One step's BSMs in vehicle-id order, with their positions as arrays: shared by every vehicle a process hosts."""

    ordered: tuple[BSM, ...]
    x_m: np.ndarray
    y_m: np.ndarray
    first_index: dict[str, int]
    count: Counter[str]


_last_fleet: tuple[tuple[BSM, ...], _Fleet] | None = None


def _fleet_of(bsms: Sequence[BSM]) -> _Fleet:
    """The fleet table of `bsms`; for a tuple (a tick's, immutable) the last one is kept and reused by identity."""
    global _last_fleet
    cached = _last_fleet
    if cached is not None and cached[0] is bsms:
        return cached[1]
    ordered = tuple(sorted(bsms, key=_by_id))
    first_index: dict[str, int] = {}
    for i, b in enumerate(ordered):
        first_index.setdefault(b.vehicle_id, i)
    fleet = _Fleet(
        ordered=ordered,
        x_m=np.fromiter((b.x_m for b in ordered), dtype=np.float64, count=len(ordered)),
        y_m=np.fromiter((b.y_m for b in ordered), dtype=np.float64, count=len(ordered)),
        first_index=first_index,
        count=Counter(b.vehicle_id for b in ordered),
    )
    if isinstance(bsms, tuple):  # the cache holds the tuple, so its identity cannot be reused while cached
        _last_fleet = (bsms, fleet)
    return fleet


def _by_id(b: BSM) -> str:
    return b.vehicle_id
