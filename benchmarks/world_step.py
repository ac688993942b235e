"""Wall time of the simulated world alone (World.advance + BSM read-out) for generated fleets; prints JSON.

Usage: .venv/bin/python benchmarks/world_step.py [--vehicles 12,24,48,100,200] [--steps 600] [--connected-share 0.5]

No agents, no arbiter, no transport: what the conductor's world costs per lockstep step, the part of the
loop that grew with the square of the fleet (neighbour search and collision check).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from sim_conductor.domain.world import World

from mindcavs.traffic import TrafficParams, generate


def run(vehicles: int, steps: int, connected_share: float) -> dict:
    spec = generate(TrafficParams(vehicles=vehicles, connected_share=connected_share, seed=0))
    world = World(spec, seed=0)
    started, cpu_started = time.perf_counter(), time.process_time()
    for _ in range(steps):
        world.advance()
        world.bsms()
    wall = time.perf_counter() - started
    cpu = time.process_time() - cpu_started
    return {
        "vehicles": vehicles,
        "steps": steps,
        "connected_share": connected_share,
        "wall_s": round(wall, 3),
        "cpu_ms_per_step": round(cpu * 1000.0 / steps, 3),
        "crashed": sum(b.crashed for b in world.bsms()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--vehicles", default="12,24,48,100,200")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--connected-share", type=float, default=0.5)
    args = parser.parse_args()
    results = [run(int(n), args.steps, args.connected_share) for n in args.vehicles.split(",")]
    print(json.dumps({"results": results, "loadavg_1m": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
