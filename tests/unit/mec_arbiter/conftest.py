"""Builders for arbiter unit tests: BSMs, requests, runs, ticks and contexts on a straight 4-lane road."""

from __future__ import annotations

from types import MappingProxyType, SimpleNamespace

import pytest
from mec_arbiter.domain import ArbiterLimits, ArbitrationContext, RulesReasoner
from mec_arbiter.service import ArbiterService
from mindcavs_proto import (
    BSM,
    ActivePlan,
    Intent,
    IntentRequest,
    Observation,
    Plan,
    PlanPrimitive,
    RoadSpec,
    RunInfo,
    ScenarioSpec,
    SceneGrid,
    Tick,
    load_scenario,
)

DT_S = 0.1
SPEED_MPS = 11.1111  # 40 km/h, the scenarios' start speed
ROAD = RoadSpec(lanes_count=4, speed_limit_mps=13.8889)


def bsm(vehicle_id: str, lane: int, x_m: float, speed_mps: float = SPEED_MPS, step: int = 0) -> BSM:
    return BSM(
        vehicle_id=vehicle_id,
        step=step,
        sim_time_s=round(step * DT_S, 9),
        x_m=x_m,
        y_m=(lane - 1) * 4.0,
        speed_mps=speed_mps,
        heading_rad=0.0,
        lane=lane,
    )


def plan(*primitives: tuple[int, float, float]) -> Plan:
    """plan((lane, speed, hold), ...)"""
    return Plan(primitives=tuple(PlanPrimitive(target_lane=lane, speed_mps=v, hold_s=h) for lane, v, h in primitives))


def request(
    vehicle_id: str,
    the_plan: Plan,
    lane: int,
    x_m: float,
    speed_mps: float = SPEED_MPS,
    step: int = 0,
    run_id: str = "r1",
    emergency: bool = False,
    sim_time_s: float | None = None,
    horizon_s: float | None = None,
    request_id: str | None = None,
    **constraints: float,
) -> IntentRequest:
    state = bsm(vehicle_id, lane, x_m, speed_mps, step)
    return IntentRequest(
        request_id=request_id or f"{vehicle_id}-{step}",
        run_id=run_id,
        vehicle_id=vehicle_id,
        step=step,
        sim_time_s=state.sim_time_s if sim_time_s is None else sim_time_s,
        intent=Intent(
            goal="keep lane",
            maneuver="adjust_speed",
            horizon_s=horizon_s if horizon_s is not None else the_plan.duration_s,
            constraints={"max_accel_mps2": 3.0, "max_decel_mps2": 6.0, **constraints},
            priority_class="emergency" if emergency else "normal",
        ),
        plan=the_plan,
        observation=Observation(
            vehicle_id=vehicle_id,
            step=step,
            sim_time_s=state.sim_time_s,
            x_m=x_m,
            y_m=state.y_m,
            heading_rad=0.0,
            speed_mps=speed_mps,
            lane=lane,
            scene=SceneGrid(cell_length_m=5.0, behind_m=50.0, ahead_m=50.0, rows=("....E....",) * 4),
        ),
    )


def active(vehicle_id: str, the_plan: Plan, lane: int, x_m: float, start_step: int, speed_mps: float = SPEED_MPS):
    return ActivePlan(
        vehicle_id=vehicle_id,
        request_id=f"{vehicle_id}-old",
        plan=the_plan,
        start_step=start_step,
        start_sim_time_s=round(start_step * DT_S, 9),
        start_x_m=x_m,
        start_lane=lane,
        start_speed_mps=speed_mps,
    )


def context(
    bsms: tuple[BSM, ...] = (),
    active_plans: tuple[ActivePlan, ...] = (),
    decided_step: int = 0,
    effective_step: int = 0,
    road: RoadSpec = ROAD,
    run_id: str = "r1",
) -> ArbitrationContext:
    return ArbitrationContext(
        run_id=run_id,
        road=road,
        dt_s=DT_S,
        decided_step=decided_step,
        effective_step=effective_step,
        bsms=MappingProxyType({b.vehicle_id: b for b in bsms}),
        active_plans=active_plans,
    )


def run_info(run_id: str = "r1", seed: int = 0, scenario: str | ScenarioSpec = "S1") -> RunInfo:
    spec = load_scenario(scenario) if isinstance(scenario, str) else scenario
    return RunInfo(run_id=run_id, scenario=spec, mode="mind", seed=seed)


def tick(step: int, bsms: tuple[BSM, ...], run: RunInfo | None = None, run_id: str = "r1", **kw) -> Tick:
    return Tick(run_id=run_id, step=step, sim_time_s=round(step * DT_S, 9), bsms=bsms, run=run, **kw)


def arbiter(
    run: RunInfo | None = None, bsms: tuple[BSM, ...] = (), reasoner=None, mec_id: str = "mec-1"
) -> ArbiterService:
    """An arbiter with a started run whose latest tick (step 0) carries `bsms`."""
    arb = ArbiterService(mec_id, reasoner or RulesReasoner(), ArbiterLimits(), config_version="test-config")
    run = run or run_info()
    arb.start_run(run)
    arb.on_tick(tick(0, bsms, run=run, run_id=run.run_id))
    return arb


@pytest.fixture
def build() -> SimpleNamespace:
    """The builders above, as `build.request(...)`, `build.plan(...)`, ..."""
    return SimpleNamespace(
        bsm=bsm,
        plan=plan,
        request=request,
        active=active,
        context=context,
        run_info=run_info,
        tick=tick,
        arbiter=arbiter,
        DT_S=DT_S,
        SPEED_MPS=SPEED_MPS,
        ROAD=ROAD,
    )
