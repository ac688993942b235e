"""Run metrics from 10 Hz telemetry (paper §VII-C, DESIGN §5) and their per-scenario, per-mode summary."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mindcavs_proto import DecodeError, ScenarioSpec, TelemetryFrame, decode

from .goals import all_goals_satisfied

MPS_TO_KMH = 3.6
# Comparisons are strict ("more than 5 km/h", "closer than 5 m"); the tolerance keeps a drop of exactly the
# threshold (which float arithmetic may render as threshold + 1e-15) from counting.
_EPS = 1e-9

SUMMARY_METRICS = ("completion_time_s", "gap_violations", "unnecessary_braking", "unnecessary_braking_windowed")


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one run; see docs/metrics.md for the exact definitions."""

    completed: bool
    completion_time_s: float
    gap_violations: int
    unnecessary_braking: int
    unnecessary_braking_windowed: int
    min_pair_distance_m: float | None  # None when no frame holds two vehicles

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


def compute_metrics(scenario: ScenarioSpec, frames: Sequence[TelemetryFrame]) -> RunMetrics:
    """All metrics of one run from its telemetry frames (in step order). ValueError if there are none."""
    completed, completion_time_s = completion(scenario, frames)
    return RunMetrics(
        completed=completed,
        completion_time_s=completion_time_s,
        gap_violations=gap_violations(scenario, frames),
        unnecessary_braking=unnecessary_braking(scenario, frames),
        unnecessary_braking_windowed=unnecessary_braking_windowed(scenario, frames),
        min_pair_distance_m=min_pair_distance_m(frames),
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
    "metrics" (as `RunMetrics.as_dict()` gives them). std is the sample std (ddof = 1; 0 for one run); ci95 is
    mean ± t(0.975, n - 1) · std / sqrt(n), [mean, mean] for one run. Scenarios and modes are sorted.
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for run in runs:
        metrics = run.get("metrics", run)
        groups.setdefault((str(run["scenario"]), str(run["mode"])), []).append(metrics)
    summary: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for scenario, mode in sorted(groups):
        rows = groups[(scenario, mode)]
        summary.setdefault(scenario, {})[mode] = {
            metric: _stats([float(row[metric]) for row in rows]) for metric in SUMMARY_METRICS
        }
    return summary
