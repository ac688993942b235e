"""In-process check of the MARL baseline: the runtime MarlPolicy, alone or behind the safety filter, on the World."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mindcavs_proto import BSM, ScenarioSpec, load_scenario
from sim_conductor.public import RunMetrics, World, all_goals_satisfied, compute_metrics
from torch import nn
from vehicle_agent.public import FilterParams, MarlPolicy, SafetyFilter, load_network, observe

GOAL_BAR = 8  # of 10 S1 runs: the bar the MARL baseline must reach to count as trained (docs/marl.md)


@dataclass(frozen=True)
class EvalSettings:
    """Per-run randomness of the check, all drawn from the run seed.

    epsilon: share of random decisions inside the policy; noise: σ of the other vehicles' position [m] and speed
    [m/s] in the BSMs the policy sees (a stand-in for the perception noise the evaluation adds later).
    """

    label: str = "greedy"
    epsilon: float = 0.0
    noise_pos_m: float = 0.0
    noise_speed_mps: float = 0.0


DEFAULT_SETTINGS = (
    EvalSettings(),
    EvalSettings("epsilon 0.05", epsilon=0.05),
    EvalSettings("noise 0.5 m / 0.2 m/s", noise_pos_m=0.5, noise_speed_mps=0.2),
)


def run_scenario(scenario: ScenarioSpec, seed: int, net: nn.Module, settings: EvalSettings = EvalSettings(),
                 safety_filter: bool = False) -> RunMetrics:
    """One run like the conductor's: lockstep at dt, every vehicle on MarlPolicy, until all goals hold or timeout.

    Perception is the vehicle agent's own `observe` on the step's BSMs; the policy gets those BSMs as the shared
    vehicle states. With `safety_filter` the node's safety filter (lane-change gate, speed bound) stands between
    the policy and the world as at run time; without it (the default) the policy drives alone.
    """
    world = World(scenario, seed=seed)
    road = scenario.road
    params = FilterParams(dt_s=scenario.dt_s, d_safe_m=scenario.d_safe_m)
    filters = {v.vehicle_id: SafetyFilter(road, params) for v in scenario.vehicles} if safety_filter else {}
    policies = {
        v.vehicle_id: MarlPolicy(net, v.goal, epsilon=settings.epsilon, seed=seed * 1_000 + i)
        for i, v in enumerate(scenario.vehicles)
    }
    rng = np.random.default_rng([seed, 7])
    max_steps = int(round(scenario.timeout_s / scenario.dt_s))
    frames = []
    while True:
        bsms = world.bsms()
        frame = world.frame()
        frames.append(frame)
        if (scenario.stop_at_goals and all_goals_satisfied(scenario, frame)) or world.step >= max_steps:
            break
        for vid, policy in policies.items():
            obs = observe(vid, bsms, road, world.step, world.sim_time_s)
            shared = _noisy(bsms, vid, rng, settings)
            target_lane, target_speed_mps = policy.act(obs, shared, road)
            offset_m = 0.0
            if safety_filter:  # the filter and its lateral clearance, as the vehicle agent applies them
                target_lane, target_speed_mps, _info = filters[vid].filter(obs, target_lane, target_speed_mps)
                offset_m = filters[vid].lateral_offset(obs, target_lane)
            world.apply_control(vid, target_lane, target_speed_mps, lateral_offset_m=offset_m)
        world.advance()
    return compute_metrics(scenario, frames)


def _noisy(bsms: Sequence[BSM], ego_id: str, rng: np.random.Generator, s: EvalSettings) -> tuple[BSM, ...]:
    if s.noise_pos_m <= 0 and s.noise_speed_mps <= 0:
        return tuple(bsms)
    out = []
    for b in bsms:
        if b.vehicle_id == ego_id:
            out.append(b)
            continue
        n = rng.normal(size=3)
        out.append(b.model_copy(update={"x_m": b.x_m + s.noise_pos_m * n[0], "y_m": b.y_m + s.noise_pos_m * n[1],
                                        "speed_mps": max(0.0, b.speed_mps + s.noise_speed_mps * n[2])}))
    return tuple(out)


def evaluate(weights: str | Path | nn.Module | None = None, scenarios: Sequence[str] = ("S1", "S2", "S3"),
             seeds: Sequence[int] = range(10), settings: Sequence[EvalSettings] = DEFAULT_SETTINGS,
             safety_filter: bool = False) -> dict[str, Any]:
    """Goal-reach counts and mean metrics per setting and scenario over `seeds` (JSON-ready).

    `weights`: a weights file, an already loaded Q-network, or None for the shipped weights.
    """
    net = weights if isinstance(weights, nn.Module) else load_network(weights)[0]
    out: dict[str, Any] = {"seeds": list(seeds), "safety_filter": safety_filter, "settings": {}}
    for s in settings:
        per_scenario: dict[str, Any] = {}
        for name in scenarios:
            spec = load_scenario(name)
            runs = [run_scenario(spec, seed, net, s, safety_filter) for seed in seeds]
            done = [r for r in runs if r.completed]
            per_scenario[spec.name] = {
                "reached": len(done),
                "runs": len(runs),
                "mean_completion_time_s": round(float(np.mean([r.completion_time_s for r in runs])), 2),
                "mean_gap_violations": round(float(np.mean([r.gap_violations for r in runs])), 2),
                "mean_unnecessary_braking_windowed": round(
                    float(np.mean([r.unnecessary_braking_windowed for r in runs])), 2),
                "min_pair_distance_m": min((r.min_pair_distance_m for r in runs if r.min_pair_distance_m is not None),
                                           default=None),
            }
        out["settings"][s.label] = {"epsilon": s.epsilon, "noise_pos_m": s.noise_pos_m,
                                    "noise_speed_mps": s.noise_speed_mps, "scenarios": per_scenario}
    return out


def meets_bar(result: dict[str, Any]) -> bool:
    """Whether the greedy policy reaches the goal in at least GOAL_BAR of the S1 runs (scaled to the run count)."""
    s1 = result["settings"]["greedy"]["scenarios"]["S1"]
    return s1["reached"] * 10 >= GOAL_BAR * s1["runs"]
