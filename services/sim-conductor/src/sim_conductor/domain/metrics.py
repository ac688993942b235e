"""Run metrics from 10 Hz telemetry (paper §VII-C, DESIGN §5) and their per-scenario, per-mode summary."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mindcavs_proto import (
    VEHICLE_LENGTH_M,
    VEHICLE_WIDTH_M,
    DecodeError,
    ScenarioSpec,
    TelemetryFrame,
    VehicleTelemetry,
    decode,
)

from .goals import all_goals_satisfied, vehicle_goal_satisfied

MPS_TO_KMH = 3.6
# Comparisons are strict ("more than 5 km/h", "closer than 5 m"); the tolerance keeps a drop of exactly the
# threshold (which float arithmetic may render as threshold + 1e-15) from counting.
_EPS = 1e-9

SUMMARY_METRICS = ("completion_time_s", "gap_violations", "unnecessary_braking", "unnecessary_braking_windowed")
# Summarised where every run of a group has them (runs recorded before they existed do not)
TRAFFIC_METRICS = (
    "goal_reach_rate", "mean_vehicle_completion_time_s", "mean_speed_mps", "mean_delay_s", "standstill_vehicle_s",
    "crashed_vehicles", "lane_conflict_frames",
)
STANDSTILL_SPEED_MPS = 2.0  # a connected vehicle slower than this is standing (or crawling)
CONFLICT_TTC_S = 1.5  # time-to-collision to the leader below this is a conflict
LATERAL_MOTION_MPS = 0.1  # lateral speed above this shows which lane a vehicle is heading for


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one run; see docs/metrics.md for the exact definitions."""

    completed: bool
    completion_time_s: float
    gap_violations: int
    unnecessary_braking: int
    unnecessary_braking_windowed: int
    min_pair_distance_m: float | None  # None when no frame holds two vehicles
    goal_reach_rate: float = 1.0
    mean_vehicle_completion_time_s: float = 0.0
    mean_speed_mps: float | None = None  # None when there is no connected vehicle
    background_mean_speed_mps: float | None = None  # None when there is no background vehicle
    mean_delay_s: float | None = None
    standstill_vehicle_s: float = 0.0
    crashed_vehicles: int = 0
    lane_conflict_frames: int = 0

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for results.json."""
        return asdict(self)


def _nearest_distances_m(frame: TelemetryFrame) -> dict[str, float]:
    """Per vehicle, the Euclidean distance to its nearest other vehicle in the frame (inf if alone)."""
    nearest = {v.vehicle_id: math.inf for v in frame.vehicles}
    vehicles = frame.vehicles
    for i, a in enumerate(vehicles):
        for b in vehicles[i + 1 :]:
            d_m = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            if d_m < nearest[a.vehicle_id]:
                nearest[a.vehicle_id] = d_m
            if d_m < nearest[b.vehicle_id]:
                nearest[b.vehicle_id] = d_m
    return nearest


def completion(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> tuple[bool, float]:
    """(completed, completion time [s]) from the first frame's time to the first frame where all goals hold.

    A run whose goals first hold later than `timeout_s` after the first frame, or never, is not completed and
    gets `timeout_s`.
    """
    if not frames:
        raise ValueError("no telemetry frames")
    t0_s = frames[0].sim_time_s
    for frame in frames:
        if all_goals_satisfied(scenario, frame):
            elapsed_s = round(frame.sim_time_s - t0_s, 6)
            if elapsed_s <= scenario.timeout_s + _EPS:
                return True, elapsed_s
            break
    return False, scenario.timeout_s


def gap_violations(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> int:
    """Number of frames in which some pair of vehicles is closer than `d_safe_m` (Euclidean on x_m, y_m)."""
    return sum(1 for frame in frames if any(d < scenario.d_safe_m - _EPS for d in _nearest_distances_m(frame).values()))


def unnecessary_braking(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> int:
    """The paper's literal count: per vehicle and pair of consecutive frames, a speed drop of more than
    `delta_b_kmh` while its nearest other vehicle at the later frame is farther than `d_conf_m`."""
    events = 0
    for prev, cur in zip(frames, frames[1:], strict=False):
        prev_speed = {v.vehicle_id: v.speed_mps for v in prev.vehicles}
        nearest = _nearest_distances_m(cur)
        for v in cur.vehicles:
            if v.vehicle_id not in prev_speed:
                continue
            drop_kmh = (prev_speed[v.vehicle_id] - v.speed_mps) * MPS_TO_KMH
            if drop_kmh > scenario.delta_b_kmh + _EPS and nearest[v.vehicle_id] > scenario.d_conf_m + _EPS:
                events += 1
    return events


def unnecessary_braking_windowed(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> int:
    """Windowed variant: a speed drop of more than `delta_b_kmh` within `braking_window_s`, same `d_conf_m` rule.

    Per vehicle, the reference is the highest speed among its frames of the last `braking_window_s` (frames i
    with t - t_i <= window) that came after its last event. An event is counted at the frame where the speed
    falls more than `delta_b_kmh` below the reference while the nearest other vehicle is farther than
    `d_conf_m`; the reference then restarts at that frame. So a long braking episode counts once per
    `delta_b_kmh` of speed shed fast enough, never once per frame; with a window of one frame this is exactly
    the literal metric.
    """
    window_s = scenario.braking_window_s
    history: dict[str, deque[tuple[float, float]]] = {}
    events = 0
    for frame in frames:
        nearest = _nearest_distances_m(frame)
        t_s = frame.sim_time_s
        for v in frame.vehicles:
            past = history.setdefault(v.vehicle_id, deque())
            while past and t_s - past[0][0] > window_s + _EPS:
                past.popleft()
            reference_mps = max((speed for _, speed in past), default=v.speed_mps)
            drop_kmh = (reference_mps - v.speed_mps) * MPS_TO_KMH
            if drop_kmh > scenario.delta_b_kmh + _EPS and nearest[v.vehicle_id] > scenario.d_conf_m + _EPS:
                events += 1
                past.clear()
            past.append((t_s, v.speed_mps))
    return events


def min_pair_distance_m(frames: Sequence[TelemetryFrame]) -> float | None:
    """Smallest Euclidean distance between any two vehicles over all frames; None if no frame holds two."""
    best = math.inf
    for frame in frames:
        best = min(best, min(_nearest_distances_m(frame).values(), default=math.inf))
    return None if math.isinf(best) else round(best, 4)


def vehicle_completion_times_s(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> dict[str, float | None]:
    """Per target vehicle: time from the first frame to the first frame where its own goal holds, or None when
    that never happens within `timeout_s`."""
    if not frames:
        raise ValueError("no telemetry frames")
    t0_s = frames[0].sim_time_s
    times: dict[str, float | None] = {}
    for vehicle_id in scenario.target_vehicle_ids:
        times[vehicle_id] = None
        for frame in frames:
            elapsed_s = round(frame.sim_time_s - t0_s, 6)
            if elapsed_s > scenario.timeout_s + _EPS:
                break
            if vehicle_goal_satisfied(scenario, vehicle_id, frame):
                times[vehicle_id] = elapsed_s
                break
    return times


def goal_reach_rate(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> float:
    """Share of target vehicles that reached their goal within the timeout (1.0 when there are none)."""
    times = vehicle_completion_times_s(scenario, frames)
    if not times:
        return 1.0
    return sum(1 for t in times.values() if t is not None) / len(times)


def mean_vehicle_completion_time_s(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> float:
    """Mean over target vehicles of their own completion time, `timeout_s` for one that never reached its goal
    (the run-level rule, vehicle by vehicle); 0.0 when there are no targets."""
    times = vehicle_completion_times_s(scenario, frames)
    if not times:
        return 0.0
    return round(math.fsum(scenario.timeout_s if t is None else t for t in times.values()) / len(times), 6)


def _samples(frames: Sequence[TelemetryFrame], connected: bool) -> list[VehicleTelemetry]:
    return [v for frame in frames for v in frame.vehicles if v.connected is connected]


def mean_speed_mps(frames: Sequence[TelemetryFrame], *, connected: bool = True) -> float | None:
    """Mean speed over every (vehicle, frame) sample of the connected (or the background) vehicles; None if none."""
    speeds = [v.speed_mps for v in _samples(frames, connected)]
    return round(math.fsum(speeds) / len(speeds), 4) if speeds else None


def free_flow_speed_mps(scenario: ScenarioSpec, vehicle_id: str) -> float:
    """The speed a vehicle would keep on an empty road: its initial speed, capped at the speed limit (the agents'
    cruise speed); the speed limit for a vehicle that starts at rest."""
    initial_mps = scenario.vehicle(vehicle_id).speed_mps
    limit_mps = scenario.road.speed_limit_mps
    return min(initial_mps, limit_mps) if initial_mps > 0 else limit_mps


def mean_delay_s(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> float | None:
    """Mean over connected vehicles of the time lost against free flow: T - D / v_free, with T the time between
    the vehicle's first and last frame and D its progress along the road (x) in that time. Negative when a
    vehicle got further than free flow would have taken it. None when there is no connected vehicle."""
    first: dict[str, tuple[float, float]] = {}
    last: dict[str, tuple[float, float]] = {}
    for frame in frames:
        for v in frame.vehicles:
            if v.connected:
                first.setdefault(v.vehicle_id, (frame.sim_time_s, v.x_m))
                last[v.vehicle_id] = (frame.sim_time_s, v.x_m)
    if not first:
        return None
    delays = []
    for vehicle_id, (t0_s, x0_m) in first.items():
        t1_s, x1_m = last[vehicle_id]
        delays.append((t1_s - t0_s) - (x1_m - x0_m) / free_flow_speed_mps(scenario, vehicle_id))
    return round(math.fsum(delays) / len(delays), 4)


def standstill_vehicle_s(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> float:
    """Vehicle-seconds of connected vehicles below STANDSTILL_SPEED_MPS: each such (vehicle, frame) sample
    counts one step, `dt_s`."""
    slow = sum(1 for v in _samples(frames, True) if v.speed_mps < STANDSTILL_SPEED_MPS - _EPS)
    return round(slow * scenario.dt_s, 6)


def crashed_vehicles(frames: Sequence[TelemetryFrame]) -> int:
    """Vehicles whose highway-env crash flag is set in some frame (a collision of two vehicles counts 2)."""
    return len({v.vehicle_id for frame in frames for v in frame.vehicles if v.crashed})


def occupied_lanes(scenario: ScenarioSpec, v: VehicleTelemetry) -> frozenset[int]:
    """The lanes a vehicle takes up in one frame: its reported lane, every lane its body overlaps laterally, and
    the lane it is heading into (see docs/metrics.md, lane-aware conflicts)."""
    width_m = scenario.road.lane_width_m
    top_lane = scenario.road.exit_lane or scenario.road.lanes_count
    half_extent_m = (VEHICLE_WIDTH_M / 2 * abs(math.cos(v.heading_rad))
                     + VEHICLE_LENGTH_M / 2 * abs(math.sin(v.heading_rad)))
    lanes = {v.lane}
    for lane in range(1, top_lane + 1):
        band_lo_m, band_hi_m = (lane - 1.5) * width_m, (lane - 0.5) * width_m  # centre (lane - 1) * width ± w / 2
        if v.y_m + half_extent_m > band_lo_m + _EPS and v.y_m - half_extent_m < band_hi_m - _EPS:
            lanes.add(lane)
    lateral_mps = v.speed_mps * math.sin(v.heading_rad)
    if abs(lateral_mps) > LATERAL_MOTION_MPS:
        side = 1 if lateral_mps > 0 else -1  # y grows with the lane number
        offset_m = v.y_m - (v.lane - 1) * width_m
        # moving away from (or still at) its lane's centre: heading into the next lane; moving toward the
        # centre: settling into the lane it is already reported in
        if offset_m * side >= -_EPS and 1 <= v.lane + side <= top_lane:
            lanes.add(v.lane + side)
    return frozenset(lanes)


def lane_conflicts(scenario: ScenarioSpec, frame: TelemetryFrame) -> list[tuple[str, str]]:
    """Pairs (follower, leader) in conflict in one frame: they share a lane (`occupied_lanes`) and the bumper gap
    |x_a - x_b| - vehicle length is below `d_safe_m`, or the follower's time to collision with its leader (the
    nearest vehicle ahead in one of the follower's lanes) is below CONFLICT_TTC_S."""
    vehicles = sorted(frame.vehicles, key=lambda v: (v.x_m, v.vehicle_id))
    lanes = [occupied_lanes(scenario, v) for v in vehicles]
    conflicts: list[tuple[str, str]] = []
    for i, follower in enumerate(vehicles):
        without_leader = set(lanes[i])  # lanes of the follower whose nearest vehicle ahead is still to be found
        for j in range(i + 1, len(vehicles)):
            shared = lanes[i] & lanes[j]
            if not shared:
                continue
            leader = vehicles[j]
            gap_m = leader.x_m - follower.x_m - VEHICLE_LENGTH_M
            if not without_leader and gap_m >= scenario.d_safe_m - _EPS:
                break  # farther vehicles are farther still, and every lane's leader has been checked
            in_conflict = gap_m < scenario.d_safe_m - _EPS
            if shared & without_leader:  # the nearest vehicle ahead in one of the follower's lanes
                without_leader -= shared
                closing_mps = (follower.speed_mps * math.cos(follower.heading_rad)
                               - leader.speed_mps * math.cos(leader.heading_rad))
                if closing_mps > _EPS and gap_m / closing_mps < CONFLICT_TTC_S - _EPS:
                    in_conflict = True
            if in_conflict:
                conflicts.append((follower.vehicle_id, leader.vehicle_id))
    return conflicts


def lane_conflict_frames(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> int:
    """Number of frames with at least one lane-aware conflict (`lane_conflicts`)."""
    return sum(1 for frame in frames if lane_conflicts(scenario, frame))


def compute_metrics(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> RunMetrics:
    """All metrics of one run from its telemetry frames (in step order). ValueError if there are none.

    `scenario` is the scenario as run (`ScenarioSpec.realised(seed)`): free-flow speeds are its initial speeds.
    """
    completed, completion_time_s = completion(scenario, frames)
    return RunMetrics(
        completed=completed,
        completion_time_s=completion_time_s,
        gap_violations=gap_violations(scenario, frames),
        unnecessary_braking=unnecessary_braking(scenario, frames),
        unnecessary_braking_windowed=unnecessary_braking_windowed(scenario, frames),
        min_pair_distance_m=min_pair_distance_m(frames),
        goal_reach_rate=round(goal_reach_rate(scenario, frames), 6),
        mean_vehicle_completion_time_s=mean_vehicle_completion_time_s(scenario, frames),
        mean_speed_mps=mean_speed_mps(frames),
        background_mean_speed_mps=mean_speed_mps(frames, connected=False),
        mean_delay_s=mean_delay_s(scenario, frames),
        standstill_vehicle_s=standstill_vehicle_s(scenario, frames),
        crashed_vehicles=crashed_vehicles(frames),
        lane_conflict_frames=lane_conflict_frames(scenario, frames),
    )


def read_telemetry(path: str | Path) -> list[TelemetryFrame]:
    """Frames of a telemetry.jsonl file (one TelemetryFrame per line, blank lines ignored).

    Raises ValueError naming the file and line of a frame that does not parse.
    """
    frames: list[TelemetryFrame] = []
    with Path(path).open(encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                frames.append(decode(TelemetryFrame, line))
            except DecodeError as exc:
                raise ValueError(f"{path}:{line_no}: {exc}") from None
    return frames


def _t_central_probability(theta: float, df: int) -> float:
    """P(|T| <= sqrt(df)·tan(theta)) for Student's t with integer df (Abramowitz & Stegun 26.7.3-4, exact)."""
    c, sn = math.cos(theta), math.sin(theta)
    c2 = c * c
    if df % 2 == 1:
        term, total = c, c if df > 1 else 0.0
        for k in range(3, df - 1, 2):  # cos θ + 2/3 cos³θ + (2·4)/(3·5) cos⁵θ + ... up to cos^(df-2)θ
            term *= c2 * (k - 1) / k
            total += term
        return 2.0 / math.pi * (theta + sn * total)
    term, total = 1.0, 1.0
    for k in range(2, df - 1, 2):  # 1 + 1/2 cos²θ + (1·3)/(2·4) cos⁴θ + ... up to cos^(df-2)θ
        term *= c2 * (k - 1) / k
        total += term
    return sn * total


def t_critical(df: int, confidence: float = 0.95) -> float:
    """Two-sided Student-t critical value: t with P(|T| <= t) = confidence (scipy's t.ppf((1 + c) / 2, df)).

    Pure Python (bisection on the exact integer-df CDF) so the summary needs no scipy.
    """
    if df < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"need df >= 1 and 0 < confidence < 1, got df={df}, confidence={confidence}")
    lo, hi = 0.0, math.pi / 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _t_central_probability(mid, df) < confidence:
            lo = mid
        else:
            hi = mid
    return math.sqrt(df) * math.tan(0.5 * (lo + hi))


def _stats(values: Sequence[float]) -> dict[str, Any]:
    n = len(values)
    mean = math.fsum(values) / n
    if n == 1:
        return {"mean": mean, "std": 0.0, "ci95": [mean, mean], "n": 1}
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in values) / (n - 1))
    half = t_critical(n - 1) * std / math.sqrt(n)
    # The lower bound is not clipped at 0 even for counts: it is the plain Student-t interval
    return {"mean": mean, "std": std, "ci95": [mean - half, mean + half], "n": n}


def summarize(runs: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """results.json "summary": {scenario: {mode: {metric: {"mean", "std", "ci95": [lo, hi], "n"}}}}.

    Each run is a mapping with "scenario", "mode" and the SUMMARY_METRICS either at top level or under
    "metrics" (as `RunMetrics.as_dict()` gives them); each of the TRAFFIC_METRICS is added for a group whose
    runs all have it (not None). std is the sample std (ddof = 1; 0 for one run); ci95 is
    mean ± t(0.975, n - 1) · std / sqrt(n), [mean, mean] for one run. Scenarios and modes are sorted.
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for run in runs:
        metrics = run.get("metrics", run)
        groups.setdefault((str(run["scenario"]), str(run["mode"])), []).append(metrics)
    summary: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for scenario, mode in sorted(groups):
        rows = groups[(scenario, mode)]
        stats = {metric: _stats([float(row[metric]) for row in rows]) for metric in SUMMARY_METRICS}
        for metric in TRAFFIC_METRICS:
            values = [row.get(metric) for row in rows]
            if all(value is not None for value in values):
                stats[metric] = _stats([float(value) for value in values])
        summary.setdefault(scenario, {})[mode] = stats
    return summary
