"""Benchmark (not a test): wall time of whole S1 runs from spawn to teardown, and conductor steps/s; prints JSON.

It composes the stack through the `mindcavs` launcher (processes only) and times the pure world in-process.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mindcavs.commands._bench import machine

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))


# A full-length (60 s) variant of S3: the exit lies beyond reach, so every run lasts until the timeout.
FULL_LENGTH_SCENARIO = (Path(__file__).parent / "S3_full_length.toml")


def whole_run(mode: str, out: Path, scenario: str = "S1") -> dict:
    started = time.perf_counter()
    proc = subprocess.run([MINDCAVS, "run", "--scenario", scenario, "--mode", mode, "--runs", "1", "--seed", "0",
                           "--out", str(out)], capture_output=True, text=True)
    wall_s = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"mindcavs run failed:\n{proc.stdout}\n{proc.stderr}")
    run = json.loads((out / "results.json").read_text())["runs"][0]
    sim_s = (run["steps"] - 1) * 0.1  # frames include t = 0
    return {
        "scenario": run["scenario"],
        "mode": mode,
        "wall_s_spawn_to_teardown": round(wall_s, 3),
        "sim_time_s": round(sim_s, 1),
        "conductor_loop_wall_s": run["wall_time_s"],
        "conductor_steps_per_s": round(run["steps"] / run["wall_time_s"], 1),
        "realtime_factor": round(sim_s / run["wall_time_s"], 1),
        "completion_time_s": run["completion_time_s"],
    }


def world_only(steps: int = 2000) -> dict:
    from mindcavs_proto import load_scenario
    from sim_conductor.domain.world import World

    world = World(load_scenario("S1"))
    started = time.perf_counter()
    for _ in range(steps):
        world.frame()
        world.advance()
    elapsed = time.perf_counter() - started
    return {"world_steps_per_s_2_vehicles": round(steps / elapsed, 1)}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        results = [whole_run(mode, Path(tmp) / mode) for mode in ("ia", "mind")]
        results += [whole_run(mode, Path(tmp) / f"full-{mode}", str(FULL_LENGTH_SCENARIO)) for mode in ("ia", "mind")]
    print(json.dumps({"benchmark": "whole_run", "runs": results, **world_only(), "machine": machine()}, indent=2))


if __name__ == "__main__":
    main()
