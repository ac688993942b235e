"""Traffic figures of `mindcavs run` output folders: goals, gap frames, slow vehicles, standstill time, mean speed.

    .venv/bin/python benchmarks/traffic_measure.py runs/x [runs/y ...]

Reads every run's `results.json` entry and `telemetry.jsonl` under the folders given and prints one JSON line per
run. A vehicle "fell below 2 m/s" when any frame after the first shows it slower than STANDSTILL_MPS; standstill
vehicle-seconds count every such vehicle-frame as one step (dt). Mean speed is over all vehicle-frames.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mindcavs_proto import ScenarioSpec, TelemetryFrame
from sim_conductor.domain.goals import vehicle_goal_satisfied

STANDSTILL_MPS = 2.0


def measure(run_dir: Path, entry: dict) -> dict:
    """The traffic figures of one run folder."""
    manifest = json.loads((run_dir / "manifest.json").read_text())
    scenario = ScenarioSpec.model_validate(manifest["scenario_spec"])
    lines = (run_dir / "telemetry.jsonl").read_text().splitlines()
    frames = [TelemetryFrame.model_validate_json(line) for line in lines]
    dt_s = scenario.dt_s
    targets = scenario.target_vehicle_ids
    reached = sum(any(vehicle_goal_satisfied(scenario, vid, f) for f in frames) for vid in targets)
    slow: set[str] = set()
    slow_steps = 0
    speeds = []
    for frame in frames[1:]:
        for v in frame.vehicles:
            speeds.append(v.speed_mps)
            if v.speed_mps < STANDSTILL_MPS:
                slow.add(v.vehicle_id)
                slow_steps += 1
    return {
        "run_id": entry["run_id"],
        "goals_reached": reached,
        "targets": len(targets),
        "gap_violation_frames": entry["gap_violations"],
        "min_pair_distance_m": entry.get("min_pair_distance_m"),
        "vehicles_below_2mps": len(slow),
        "standstill_vehicle_s": round(slow_steps * dt_s, 1),
        "mean_speed_mps": round(sum(speeds) / max(1, len(speeds)), 2),
        "decisions": entry.get("decisions"),
    }


def main(folders: list[str]) -> None:
    for folder in folders:
        results = json.loads((Path(folder) / "results.json").read_text())
        for entry in results["runs"] if isinstance(results, dict) else results:
            print(json.dumps(measure(Path(entry["dir"]), entry)))


if __name__ == "__main__":
    main(sys.argv[1:])
