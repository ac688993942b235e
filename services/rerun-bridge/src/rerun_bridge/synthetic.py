"""A synthetic run as the wire would carry it (ticks, controls, an intent, audit records), for tests and the benchmark.

Nothing here runs a service: the messages are built by hand from a scenario so the bridge can be fed
exactly what a real run publishes, with known counts. V1 asks for a multi-lane change at step 5, the
MEC revises it (PLAN) with effect at step 12; V2 asks to slow down a little at step 20 and gets an ACK.
"""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import (
    BSM,
    GENESIS_HASH,
    AuditRecord,
    Control,
    Intent,
    IntentRequest,
    Observation,
    Plan,
    PlanPrimitive,
    RunInfo,
    ScenarioSpec,
    SceneGrid,
    Tick,
    ValidatorVerdict,
    load_scenario,
    seal,
)
from mindcavs_proto.sim import VehicleStatus

from .geometry import lane_center_y

MEC_ID = "mec-synthetic"


@dataclass(frozen=True)
class SyntheticRun:
    """Every message of one run, in publication order per kind."""

    info: RunInfo
    ticks: list[Tick]
    controls: list[Control]
    intents: list[IntentRequest]
    audits: list[AuditRecord]

    @property
    def run_id(self) -> str:
        return self.info.run_id

    def in_order(self) -> list[object]:
        """All messages interleaved as a run publishes them: tick k, then its intents, controls, decisions."""
        by_step: dict[int, list[object]] = {}
        for m in [*self.intents, *self.controls]:
            by_step.setdefault(m.step, []).append(m)  # type: ignore[attr-defined]
        decided: dict[int, list[AuditRecord]] = {}
        for r in self.audits:
            decided.setdefault(r.step, []).append(r)
        out: list[object] = []
        for tick in self.ticks:
            out.append(tick)
            out.extend(decided.get(tick.step, []))
            out.extend(sorted(by_step.get(tick.step, []), key=lambda m: (type(m).__name__ != "IntentRequest",)))
        return out


def _observation(bsm: BSM, others: list[BSM]) -> Observation:
    return Observation(
        vehicle_id=bsm.vehicle_id, step=bsm.step, sim_time_s=bsm.sim_time_s, x_m=bsm.x_m, y_m=bsm.y_m,
        heading_rad=bsm.heading_rad, speed_mps=bsm.speed_mps, lane=bsm.lane,
        scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("." * 21,) * 4),
        neighbours=tuple(others),
    )


def synthetic_run(
    steps: int = 60, scenario: ScenarioSpec | None = None, seed: int = 0, run_id: str | None = None
) -> SyntheticRun:
    """A run of `steps + 1` ticks (0..steps, the last one final) on `scenario` (default S1) with two decisions."""
    scenario = scenario or load_scenario("S1")
    road, dt = scenario.road, scenario.dt_s
    info = RunInfo(run_id=run_id or f"{scenario.name}-mind-s{seed}", scenario=scenario, mode="mind", seed=seed)
    v1, v2 = scenario.vehicles[0], scenario.vehicles[1]
    proposed = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=12.5, hold_s=2.5),
                                PlanPrimitive(target_lane=3, speed_mps=12.5, hold_s=2.5),
                                PlanPrimitive(target_lane=4, speed_mps=12.5, hold_s=2.5)))
    revised = Plan(primitives=(PlanPrimitive(target_lane=v1.lane, speed_mps=13.0, hold_s=1.0),
                               *proposed.primitives))
    slower = Plan(primitives=(PlanPrimitive(target_lane=v2.lane, speed_mps=10.0, hold_s=3.0),))
    request_step, decided_step, effective_step = 5, 6, 12
    v2_request, v2_decided, v2_effective = 20, 21, 24

    def lateral(step: int) -> float:
        """V1's y: lane changes of 2.5 s each from 1 s after the revised plan takes effect."""
        t = (step - effective_step) * dt - 1.0
        lane_f = min(max(t / 2.5, 0.0), 3.0)
        return lane_center_y(v1.lane, road) + lane_f * road.lane_width_m

    ticks: list[Tick] = []
    controls: list[Control] = []
    x = {v1.vehicle_id: v1.x_m, v2.vehicle_id: v2.x_m}
    speed = {v1.vehicle_id: v1.speed_mps, v2.vehicle_id: v2.speed_mps}
    bsms_at: dict[int, list[BSM]] = {}
    for step in range(steps + 1):
        t = round(step * dt, 9)
        y1 = lateral(step)
        lane1 = int(round(y1 / road.lane_width_m)) + 1
        bsms = [
            BSM(vehicle_id=v1.vehicle_id, step=step, sim_time_s=t, x_m=x[v1.vehicle_id], y_m=y1,
                speed_mps=speed[v1.vehicle_id], heading_rad=0.08 if 0 < (lateral(step + 1) - y1) else 0.0,
                lane=lane1),
            BSM(vehicle_id=v2.vehicle_id, step=step, sim_time_s=t, x_m=x[v2.vehicle_id],
                y_m=lane_center_y(v2.lane, road), speed_mps=speed[v2.vehicle_id], heading_rad=0.0, lane=v2.lane),
        ]
        bsms_at[step] = bsms
        final = step == steps
        closed = ("V1-req-1",) if step == request_step + 1 else ("V2-req-1",) if step == v2_request + 1 else ()
        ticks.append(Tick(run_id=info.run_id, step=step, sim_time_s=t, bsms=tuple(bsms), requests_closed=closed,
                          run=info if step == 0 else None, final=final))
        if final:
            break
        s1: VehicleStatus = ("awaiting_approval" if request_step <= step < effective_step
                             else "executing" if effective_step <= step < effective_step + 85 else "cruising")
        s2: VehicleStatus = ("awaiting_approval" if v2_request <= step < v2_effective
                             else "executing" if v2_effective <= step < v2_effective + 30 else "cruising")
        controls.append(Control(run_id=info.run_id, vehicle_id=v1.vehicle_id, step=step, target_lane=lane1,
                                target_speed_mps=speed[v1.vehicle_id], status=s1,
                                request_id="V1-req-1" if step == request_step else None))
        controls.append(Control(run_id=info.run_id, vehicle_id=v2.vehicle_id, step=step, target_lane=v2.lane,
                                target_speed_mps=speed[v2.vehicle_id], status=s2,
                                request_id="V2-req-1" if step == v2_request else None))
        if step >= effective_step:
            speed[v1.vehicle_id] = min(13.0, speed[v1.vehicle_id] + 0.3)
        if v2_effective <= step < v2_effective + 30:
            speed[v2.vehicle_id] = max(10.0, speed[v2.vehicle_id] - 0.3)
        for vid in x:
            x[vid] += speed[vid] * dt

    def request(vid: str, rid: str, step: int, plan: Plan, maneuver: str, goal: object) -> IntentRequest:
        bsms = bsms_at[step]
        ego = next(b for b in bsms if b.vehicle_id == vid)
        return IntentRequest(
            request_id=rid, run_id=info.run_id, vehicle_id=vid, step=step, sim_time_s=ego.sim_time_s,
            intent=Intent(goal=goal, maneuver=maneuver, horizon_s=plan.duration_s),  # type: ignore[arg-type]
            plan=plan, observation=_observation(ego, [b for b in bsms if b.vehicle_id != vid]),
        )

    r1 = request(v1.vehicle_id, "V1-req-1", request_step, proposed, "multi_lane_change", v1.goal)
    r2 = request(v2.vehicle_id, "V2-req-1", v2_request, slower, "adjust_speed", v2.goal)
    audits: list[AuditRecord] = []
    prev = GENESIS_HASH
    for seq, (req, kind, approved, decided, eff, rationale, latency) in enumerate([
        (r1, "PLAN", revised, decided_step, effective_step,
         "revised: hold Lane 1 for 1.0 s at 13 m/s so V2 stays clear, then Lanes 2-4", 0.41),
        (r2, "ACK", slower, v2_decided, v2_effective, "no conflict with active plans", 0.18),
    ]):
        if req.step > steps - 2:
            continue
        record = seal(AuditRecord(
            record_id=f"{MEC_ID}:{seq}", mec_id=MEC_ID, seq=seq, run_id=info.run_id, request_id=req.request_id,
            vehicle_id=req.vehicle_id, kind=kind, step=decided, sim_time_s=round(decided * dt, 9),  # type: ignore[arg-type]
            effective_step=eff, wall_time_unix_s=1_700_000_000.0 + seq, arbitration_latency_ms=latency,
            reasoner="rules", config_version="synthetic", intent=req.intent, plan=req.plan, approved_plan=approved,
            observation=req.observation, rationale=rationale, verdict=ValidatorVerdict(ok=True), prev_hash=prev,
        ))
        prev = record.hash
        audits.append(record)
    return SyntheticRun(info=info, ticks=ticks, controls=controls, intents=[r1], audits=audits)
