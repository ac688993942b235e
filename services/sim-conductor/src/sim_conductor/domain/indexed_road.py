"""highway-env's Road with neighbour search over position-sorted lanes and a sorted collision broad phase, and its
RoadNetwork with a closest-lane search that skips lanes which cannot be the closest."""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork

_NEIGHBOUR_MARGIN_M = 1.0  # the margin highway-env's neighbour_vehicles gives lane.on_lane
_BROAD_PHASE_SLACK_M = 1e-6  # [m] keeps every pair whose exact pre-check could pass despite rounding


class IndexedRoadNetwork(RoadNetwork):
    """A `RoadNetwork` whose `get_closest_lane_index` gives highway-env's answer while measuring few lanes.

    Every vehicle asks it after every substep, and highway-env measures its weighted distance to every lane of
    the network (every lane of every segment). For a straight lane along +x that distance is
    |r| + max(s - length, 0) + max(-s, 0) + |heading offset|, and the same sum without the heading term is
    computed here exactly as highway-env computes its first three terms (s and r are the plain x and y
    differences: its dot products with (1, 0) and (-0, 1) add exact zeros). Adding a non-negative term never
    lowers a float sum, so that sum is a lower bound. Lanes are measured with highway-env's own
    `distance_with_heading` in increasing order of it, until the next bound exceeds the best distance found;
    the first lane (in highway-env's order) at the smallest distance is returned, which is `np.argmin`'s
    choice. Networks with other lanes, and non-finite positions or headings, use highway-env's search.
    """

    def __init__(self) -> None:
        super().__init__()
        self._straight: list[tuple[LaneIndex, StraightLane, float, float, float]] | None = None
        self._straight_count = -1

    def _straight_lanes(self) -> list[tuple[LaneIndex, StraightLane, float, float, float]] | None:
        """(index, lane, start x, start y, length) of every lane in highway-env's order; None unless all are +x."""
        count = sum(len(lanes) for to_dict in self.graph.values() for lanes in to_dict.values())
        if count != self._straight_count:  # lanes were added since: rebuilt
            table: list[tuple[LaneIndex, StraightLane, float, float, float]] | None = []
            for _from, to_dict in self.graph.items():
                for _to, lanes in to_dict.items():
                    for _id, lane in enumerate(lanes):
                        if table is None or not _along_x(lane):
                            table = None
                            continue
                        table.append(((_from, _to, _id), lane, lane.start[0], lane.start[1], lane.length))
            self._straight, self._straight_count = table, count
        return self._straight

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        table = self._straight_lanes()
        x, y = position[0], position[1]
        if (not table or not (math.isfinite(x) and math.isfinite(y))
                or (heading is not None and not math.isfinite(heading))):
            return super().get_closest_lane_index(position, heading)
        bounds = []
        for order, (_index, _lane, x0, y0, length) in enumerate(table):
            s, r = float(x - x0), float(y - y0)
            bounds.append((abs(r) + max(s - length, 0) + max(0 - s, 0), order))
        bounds.sort()
        best, measured = math.inf, []
        for bound, order in bounds:
            if bound > best:
                break
            distance = table[order][1].distance_with_heading(position, heading)
            measured.append((distance, order))
            best = min(best, distance)
        return table[min(measured)[1]][0]


def _along_x(lane: object) -> bool:
    return (type(lane) is StraightLane and lane.direction[0] == 1.0 and lane.direction[1] == 0.0
            and lane.direction_lateral[1] == 1.0 and lane.direction_lateral[0] == 0.0)


class IndexedRoad(Road):
    """A `Road` whose `neighbour_vehicles` and collision check give highway-env's answers without N^2 loops.

    highway-env scans every vehicle for each neighbour query (IDM/MOBIL ask several per vehicle and
    substep) and checks every pair for collisions after each substep. Here, between two `step` calls
    (positions only change there), each queried lane keeps the vehicles on it sorted by longitudinal
    coordinate, computed once, and a query is a bisection in that list. Ties and the lane-membership
    test are highway-env's exactly: the front vehicle is the last (in list order) at the smallest s >= own
    s, the rear the first at the largest s < own s. The collision check sorts by x and hands only pairs
    that can pass highway-env's own spherical pre-check to `handle_collisions`, in the original pair
    order, so crashes and impacts are the same. Roads with objects or connected-lane search, and lanes
    that are not straight along +x, use highway-env's code.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._lanes: dict[object, tuple[list[float], list[int]]] = {}
        self._index: dict[int, int] | None = None  # id(vehicle) -> position in self.vehicles
        self._positions: np.ndarray | None = None
        self._indexed_count = -1
        self._stepping = False

    def invalidate(self) -> None:
        """Forget the lane index (call after moving vehicles or changing `vehicles` outside `step`)."""
        self._lanes.clear()
        self._index = None
        self._positions = None
        self._indexed_count = -1

    # --- neighbour search ---------------------------------------------------------------------------------------

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """highway-env's `Road.neighbour_vehicles` (same vehicles, same tie-breaking), by bisection."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        if (
            self._stepping
            or self.objects
            or self.neighbour_vehicles_connected_lanes
            or not isinstance(lane_index, tuple)
        ):
            return super().neighbour_vehicles(vehicle, lane_index)
        if self._indexed_count != len(self.vehicles):
            self.invalidate()
            self._indexed_count = len(self.vehicles)
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        if s != s:  # NaN: highway-env's comparisons all fail
            return None, None
        view = self._lanes.get(lane_index)
        if view is None:
            view = self._lanes[lane_index] = self._lane_view(lane)
        s_sorted, rows = view
        if self._index is None:
            self._index = {id(v): k for k, v in enumerate(self.vehicles)}
        me = self._index.get(id(vehicle), -1)
        vehicles = self.vehicles
        front = rear = None
        i, n = bisect_left(s_sorted, s), len(s_sorted)
        while i < n and front is None:  # groups of equal s from the smallest s >= own s: the last one not self
            end = bisect_right(s_sorted, s_sorted[i], i)
            for k in range(end - 1, i - 1, -1):
                if rows[k] != me:
                    front = vehicles[rows[k]]
                    break
            i = end
        k = bisect_left(s_sorted, s) - 1
        while k >= 0 and rear is None:  # groups of equal s from the largest s < own s: the first one not self
            begin = bisect_left(s_sorted, s_sorted[k], 0, k)
            for j in range(begin, k + 1):
                if rows[j] != me:
                    rear = vehicles[rows[j]]
                    break
            k = begin - 1
        return front, rear

    def _lane_view(self, lane) -> tuple[list[float], list[int]]:
        """(s, row) of every vehicle on `lane` (highway-env's on_lane with its margin), sorted by s, stable."""
        vehicles = self.vehicles
        if type(lane) is StraightLane and lane.direction[0] == 1.0 and lane.direction[1] == 0.0:
            if self._positions is None:
                self._positions = np.array([v.position for v in vehicles], dtype=float).reshape(-1, 2)
            # direction (1, 0): np.dot(position - start, direction) is exactly the x difference (and the
            # lateral coordinate the y difference), whatever order the dot product adds in
            s = self._positions[:, 0] - lane.start[0]
            lat = self._positions[:, 1] - lane.start[1]
            on = (
                (np.abs(lat) <= lane.width_at(0.0) / 2 + _NEIGHBOUR_MARGIN_M)
                & (-lane.VEHICLE_LENGTH <= s)
                & (s < lane.length + lane.VEHICLE_LENGTH)
            )
            rows = np.flatnonzero(on)
            order = np.argsort(s[rows], kind="stable")
            return s[rows][order].tolist(), rows[order].tolist()
        found: list[tuple[float, int]] = []
        for k, v in enumerate(vehicles):
            s_v, lat_v = lane.local_coordinates(v.position)
            if lane.on_lane(v.position, s_v, lat_v, margin=_NEIGHBOUR_MARGIN_M):
                found.append((s_v, k))
        found.sort()  # by s, ties by row: a stable order
        return [f[0] for f in found], [f[1] for f in found]

    # --- dynamics and collisions -------------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """highway-env's `Road.step`: every vehicle steps, then pairs are checked for collisions in order."""
        self.invalidate()
        if self.objects:
            self._stepping = True
            try:
                super().step(dt)
            finally:
                self._stepping = False
            return
        self._stepping = True
        try:
            for vehicle in self.vehicles:
                vehicle.step(dt)
        finally:
            self._stepping = False
        vehicles = self.vehicles
        for i, j in self._collision_candidates(dt):
            vehicles[i].handle_collisions(vehicles[j], dt)

    def _collision_candidates(self, dt: float) -> list[tuple[int, int]]:
        """Pairs (i < j, in highway-env's loop order) that can pass `_is_colliding`'s spherical pre-check.

        A pair is skipped there when the centre distance exceeds (diag_i + diag_j) / 2 + speed_i * dt;
        |x_i - x_j| bounds that distance from below, so pairs further apart in x than the largest such
        threshold are skipped here as well. Vehicles with a non-finite position or speed (where the
        pre-check's comparison cannot be predicted) are paired with everyone.
        """
        vehicles = self.vehicles
        n = len(vehicles)
        if n < 2:
            return []
        x = np.fromiter((v.position[0] for v in vehicles), float, n)
        y = np.fromiter((v.position[1] for v in vehicles), float, n)
        speed = np.fromiter((v.speed for v in vehicles), float, n)
        diagonal = np.fromiter((v.diagonal for v in vehicles), float, n)
        finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(speed) & np.isfinite(diagonal)
        pairs: set[tuple[int, int]] = set()
        rows = np.flatnonzero(finite)
        if rows.size > 1:
            reach = float(diagonal[rows].max()) + max(0.0, float(speed[rows].max()) * dt) + _BROAD_PHASE_SLACK_M
            order = rows[np.argsort(x[rows], kind="stable")]
            upto = np.searchsorted(x[order], x[order] + reach, side="right")
            count = upto - np.arange(1, order.size + 1)  # sorted neighbours after each within reach in x
            a = np.repeat(np.arange(order.size), count)
            b = np.arange(a.size) - np.repeat(np.cumsum(count) - count, count) + a + 1
            i, j = np.minimum(order[a], order[b]), np.maximum(order[a], order[b])
            # the pre-check's own threshold, with slack: what it could let through
            threshold = (diagonal[i] + diagonal[j]) / 2 + speed[i] * dt + _BROAD_PHASE_SLACK_M
            close = np.hypot(x[j] - x[i], y[j] - y[i]) <= threshold
            pairs.update(zip(i[close].tolist(), j[close].tolist(), strict=True))
        for i in np.flatnonzero(~finite).tolist():
            pairs.update((min(i, j), max(i, j)) for j in range(n) if j != i)
        return sorted(pairs)
