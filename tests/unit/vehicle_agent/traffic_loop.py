"""The lockstep run in one process: the conductor's real world, the real arbiter core, the real agents and filters.

What the three node processes do at every step, without Zenoh (`sim_conductor.node.run_once`,
`mec_arbiter.node._handle_tick`, `vehicle_agent.node._handle_tick`): Tick(k) carries the BSMs and the ids of the
requests sent at k - 1; the arbiter decides those at k; each agent is handed a decision that is due, perceives
(seeded noise), decides, passes its command through its safety filter; the world applies every control and
advances. Fast enough for property tests over many small fleets (no processes, no network).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mec_arbiter.domain import Arbiter, ArbiterLimits, RulesReasoner
from mindcavs_proto import Decision, IntentRequest, RunInfo, ScenarioSpec, Tick
from sim_conductor.domain.goals import vehicle_goal_satisfied
from sim_conductor.domain.world import World, frame_from_bsms
from vehicle_agent.domain.lanes import turn_signal
from vehicle_agent.domain.mind import MindAgent
from vehicle_agent.domain.perception import observe, perceive, perception_rng
from vehicle_agent.domain.safety_filter import FilterParams, SafetyFilter

STANDSTILL_MPS = 2.0
NOISE_X_M = 0.3  # the agents' default perception noise (vehicle_agent.settings)
NOISE_SPEED_MPS = 0.15


@dataclass
class LoopResult:
    """What a closed-loop run did, per vehicle and overall."""

    steps: int = 0
    min_distance_m: float = math.inf
    gap_frames: int = 0  # frames with some pair closer than d_safe (the paper's Euclidean metric)
    reached: set[str] = field(default_factory=set)  # target vehicles that reached their goal
    close_pairs: list[tuple] = field(default_factory=list)  # (step, a, b, distance) of every pair under d_safe
    min_speed_mps: dict[str, float] = field(default_factory=dict)
    standstill_steps: dict[str, int] = field(default_factory=dict)
    crashed: set[str] = field(default_factory=set)
    decisions: list[Decision] = field(default_factory=list)
    requests: list[IntentRequest] = field(default_factory=list)
    agents: dict[str, MindAgent] = field(default_factory=dict)

    def nacked_as_infeasible(self) -> list[str]:
        """Rationales of NACKs that named an impossible speed change."""
        return [d.rationale for d in self.decisions
                if d.kind == "NACK" and ("cannot accelerate" in d.rationale or "cannot decelerate" in d.rationale)]


def run_closed_loop(scenario: ScenarioSpec, mode: str = "mind", seed: int = 0, steps: int | None = None) -> LoopResult:
    """One run of `scenario` in `mode` (mind or fcfs) for `steps` steps (default: its timeout)."""
    world = World(scenario, seed=seed)
    run_id = f"{scenario.name}-{mode}-s{seed}"
    info = RunInfo(run_id=run_id, scenario=scenario, mode=mode, seed=seed)  # type: ignore[arg-type]
    arbiter = Arbiter("mec-loop", RulesReasoner(), ArbiterLimits())  # the pure core: no clock, no sealing
    road, dt_s = scenario.road, scenario.dt_s
    agents: dict[str, MindAgent] = {}
    filters: dict[str, SafetyFilter] = {}
    rngs = {}
    for spec in scenario.vehicles:
        vid = spec.vehicle_id
        agent = MindAgent(
            vid, spec.goal, road, dt_s, retry_jitter_s=1.0 if mode == "fcfs" else 0.0,
            open_gap_after_nack=mode == "fcfs", seek_gap_after_nack=mode == "mind", priority_class=spec.priority_class,
        )
        agent.reset(run_id, seed)
        agents[vid] = agent
        filters[vid] = SafetyFilter(road, FilterParams(dt_s=dt_s, d_safe_m=scenario.d_safe_m))
        rngs[vid] = perception_rng(seed, vid)
    result = LoopResult(agents=agents)
    submitted: dict[str, IntentRequest] = {}
    decided: dict[str, Decision] = {}
    closed: tuple[str, ...] = ()
    total = steps if steps is not None else int(round(scenario.timeout_s / dt_s))
    for _ in range(total):
        step, t_s = world.step, world.sim_time_s
        bsms = world.bsms()
        tick = Tick(run_id=run_id, step=step, sim_time_s=t_s, bsms=bsms, requests_closed=closed,
                    run=info if step == 0 else None)
        if step == 0:
            arbiter.start_run(info)
        arbiter.on_tick(tick)
        if closed:
            for outcome in arbiter.decide_iter([submitted.pop(r) for r in closed], decided_step=step):
                decided[outcome.request.request_id] = outcome.decision
                result.decisions.append(outcome.decision)
        sent = []
        for vid in sorted(agents):
            agent = agents[vid]
            due = agent.pending_request_needing_reply(step)
            if due is not None:
                agent.on_decision(decided.pop(due))
            seen = perceive(vid, bsms, rngs[vid], x_sigma_m=NOISE_X_M, speed_sigma_mps=NOISE_SPEED_MPS)
            obs = observe(vid, seen, road, step, t_s)
            out = agent.on_tick(obs, step, t_s)
            lane, speed, _ = filters[vid].filter(obs, out.target_lane, out.target_speed_mps)
            signal = turn_signal(obs.lane, out.target_lane) or agent.lane_change_due(obs.lane, step)
            world.apply_control(vid, lane, max(0.0, speed), signal, filters[vid].lateral_offset(obs, lane))
            if out.request is not None:
                submitted[out.request.request_id] = out.request
                result.requests.append(out.request)
                sent.append(out.request.request_id)
        closed = tuple(sent)
        world.advance()
        result.steps += 1
        _record(world, scenario, result)
    return result


def _record(world: World, scenario: ScenarioSpec, result: LoopResult) -> None:
    cars = world.bsms()
    frame = frame_from_bsms(world.step, world.sim_time_s, cars)
    result.reached |= {vid for vid in scenario.target_vehicle_ids if vehicle_goal_satisfied(scenario, vid, frame)}
    closest = math.inf
    for i, a in enumerate(cars):
        for b in cars[i + 1:]:
            distance = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            closest = min(closest, distance)
            if distance < scenario.d_safe_m:
                result.close_pairs.append((world.step, a.vehicle_id, b.vehicle_id, round(distance, 2)))
    result.min_distance_m = min(result.min_distance_m, closest)
    result.gap_frames += int(closest < scenario.d_safe_m)
    for a in cars:
        result.min_speed_mps[a.vehicle_id] = min(result.min_speed_mps.get(a.vehicle_id, math.inf), a.speed_mps)
        slow = int(a.speed_mps < STANDSTILL_MPS)
        result.standstill_steps[a.vehicle_id] = result.standstill_steps.get(a.vehicle_id, 0) + slow
        if a.crashed:
            result.crashed.add(a.vehicle_id)
