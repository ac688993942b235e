"""The arbiter's region-wide pass over the tick's BSM table finds exactly the vehicles the reference pass finds."""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mec_arbiter.domain.context import ArbiterLimits, ArbitrationContext
from mec_arbiter.domain.validator import BsmTable, relevant_vehicles
from mindcavs_proto import BSM, ActivePlan, Intent, IntentRequest, Observation, Plan, PlanPrimitive, RoadSpec, SceneGrid

ROAD = RoadSpec(lanes_count=4, length_m=5000.0)
speeds = st.one_of(st.floats(-5.0, 45.0), st.sampled_from([0.0, -0.0, 13.89, float("nan"), float("inf")]))
vehicle = st.tuples(
    st.floats(0.0, 3000.0),  # x
    speeds,
    st.integers(0, 30),  # step of its latest BSM
    st.sampled_from(["bsm", "bsm+plan", "plan"]),
)


def _bsm(vid: str, x: float, v: float, step: int) -> BSM:
    return BSM(
        vehicle_id=vid, step=step, sim_time_s=round(step * 0.1, 9), x_m=x, y_m=0.0, speed_mps=v, heading_rad=0.0, lane=1
    )


def _plan(vid: str, x: float, step: int) -> ActivePlan:
    plan = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=12.0, hold_s=3.0),))
    return ActivePlan(
        vehicle_id=vid,
        request_id=f"{vid}-0",
        plan=plan,
        start_step=step,
        start_sim_time_s=step / 10,
        start_x_m=x,
        start_lane=1,
        start_speed_mps=12.0,
    )


def _request(x: float, hold_s: float) -> IntentRequest:
    plan = Plan(primitives=(PlanPrimitive(target_lane=3, speed_mps=12.0, hold_s=hold_s),))
    observation = Observation(
        vehicle_id="R",
        step=30,
        sim_time_s=3.0,
        x_m=x,
        y_m=0.0,
        heading_rad=0.0,
        speed_mps=12.0,
        lane=1,
        scene=SceneGrid(cell_length_m=5.0, behind_m=5.0, ahead_m=5.0, rows=("....",)),
    )
    return IntentRequest(
        request_id="R:30",
        run_id="r",
        vehicle_id="R",
        step=30,
        sim_time_s=3.0,
        intent=Intent(goal="keep lane", maneuver="lane_change_left", horizon_s=hold_s),
        plan=plan,
        observation=observation,
    )


@settings(max_examples=300, deadline=None)
@given(
    others=st.lists(vehicle, max_size=40),
    own=st.one_of(st.none(), st.tuples(st.floats(0.0, 3000.0), speeds)),
    own_has_plan=st.booleans(),
    request_x=st.floats(0.0, 3000.0),
    hold_s=st.floats(0.5, 20.0),
    effective=st.tuples(st.integers(30, 40), st.integers(0, 15)),
)
def test_table_pass_equals_reference_pass(others, own, own_has_plan, request_x, hold_s, effective):
    bsms: dict[str, BSM] = {}
    plans: dict[str, ActivePlan] = {}
    for i, (x, v, step, kind) in enumerate(others):
        vid = f"V{i}"
        if kind != "plan":
            bsms[vid] = _bsm(vid, x, v, step)
        if kind != "bsm":
            plans[vid] = _plan(vid, x, step)
    if own is not None:
        bsms["R"] = _bsm("R", own[0], own[1], 30)
    if own_has_plan:
        plans["R"] = _plan("R", request_x, 25)
    ack_step, extra = effective
    full = ArbitrationContext(
        run_id="r",
        road=ROAD,
        dt_s=0.1,
        decided_step=30,
        effective_step=ack_step,
        bsms=MappingProxyType(dict(bsms)),
        active_plans=tuple(plans[v] for v in sorted(plans)),
        revision_effective_step=ack_step + extra,
    )
    request = _request(request_x, hold_s)
    limits = ArbiterLimits()
    with np.errstate(invalid="ignore"):  # an infinite speed times a zero time is NaN on both paths
        expected = relevant_vehicles(request, full, limits)
        got = relevant_vehicles(request, full, limits, table=BsmTable.of(full.bsms), plans=MappingProxyType(plans))
    assert got == expected
    assert "R" in got
