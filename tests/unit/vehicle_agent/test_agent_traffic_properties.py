"""Closed-loop property: small generated all-connected fleets in mind mode never stall and never collide.

Each seed makes a fleet of 6-8 connected vehicles on 3 or 4 lanes (rows of staggered vehicles, 40 km/h +- a little,
about 60 % with a goal on the far side) and runs it for 40 s in one process: the conductor's world, the arbiter
core, every agent and safety filter (traffic_loop.py). On a free highway nothing in the coordination may bring a
connected vehicle under 2 m/s, nobody crashes, and no proposal is refused as undrivable.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from mindcavs_proto import ScenarioSpec, load_scenario

from .traffic_loop import STANDSTILL_MPS, run_closed_loop

SEEDS = range(12)
TRAFFIC = Path(__file__).parents[2] / "data" / "traffic"
GOALS = ("move to the leftmost lane", "move to the rightmost lane")


def generated_fleet(seed: int) -> ScenarioSpec:
    """A small dense all-connected fleet drawn from `seed` (a free highway: nothing ahead of the front row)."""
    rng = random.Random(f"fleet:{seed}")
    lanes = rng.choice((3, 4))
    count = rng.randint(6, 8)
    row_gap_m = rng.uniform(26.0, 36.0)
    stagger = list(range(lanes))
    rng.shuffle(stagger)
    vehicles = []
    for i in range(count):
        lane = 1 + i % lanes
        row = i // lanes
        goal = "keep lane"
        if rng.random() < 0.6:  # toward the far side: the changes cross each other
            goal = GOALS[0] if lane > (lanes + 1) / 2 else GOALS[1]
        vehicles.append({
            "vehicle_id": f"V{i + 1}", "lane": lane, "goal": goal,
            "x_m": round(20.0 + row * row_gap_m + stagger[lane - 1] * rng.uniform(5.0, 9.0), 1),
            "speed_mps": round(11.1111 + rng.uniform(-0.6, 0.6), 4),
        })
    return ScenarioSpec.model_validate({
        "name": f"fleet{seed}", "timeout_s": 40.0, "vehicles": vehicles,
        "road": {"lanes_count": lanes, "length_m": 1500.0, "speed_limit_mps": 13.8889},
    })


@pytest.mark.parametrize("seed", SEEDS)
def test_mind_fleets_keep_moving_and_never_collide(seed):
    scenario = generated_fleet(seed)
    result = run_closed_loop(scenario, "mind", seed=seed)
    assert result.crashed == set()
    slow = {vid: round(v, 2) for vid, v in result.min_speed_mps.items() if v < STANDSTILL_MPS}
    assert slow == {}, f"fell below {STANDSTILL_MPS} m/s: {slow}"
    assert result.nacked_as_infeasible() == []


def test_the_collapse_fixture_flows_in_mind_mode():
    # vehicle-agent 0.2.0 crashed V2 into V4 here (a two-lane jump after a held change) and stopped five vehicles,
    # then refused V2's plans as undrivable for the rest of the run (docs/traffic.md)
    scenario = load_scenario(TRAFFIC / "collapse12.toml")
    result = run_closed_loop(scenario, "mind", seed=0)
    assert result.crashed == set()
    assert min(result.min_speed_mps.values()) >= STANDSTILL_MPS
    assert result.nacked_as_infeasible() == []
    assert len(result.reached) >= 6  # of 8 (0.2.0: 5)
