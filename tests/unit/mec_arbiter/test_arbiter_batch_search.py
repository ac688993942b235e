"""The revision search's batched occupancies and conflict check give exactly what the one-plan versions give."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain.occupancy import Dynamics, Occupancy, plan_occupancy, plan_occupancy_batch, state_occupancy
from mec_arbiter.domain.revision import CandidatePrimitive
from mec_arbiter.domain.traffic import Prediction, SafetyRules, Traffic
from mindcavs_proto import BSM, Plan

DT = 0.1
DYNAMICS = (Dynamics(), Dynamics(lane_width_m=3.5, speed_tau_s=0.4, lane_change_s=2.0))


def _random_plans(rng: np.random.Generator, count: int) -> list[tuple[CandidatePrimitive, ...]]:
    plans = []
    for _ in range(count):
        lane = int(rng.integers(1, 5))
        prims = []
        for _ in range(int(rng.integers(1, 6))):
            lane = int(np.clip(lane + rng.choice([-2, -1, 0, 0, 1, 2]), 1, 5))
            speed = float(rng.choice([0.0, 5.0, 11.1111, 13.9, float(rng.uniform(0.0, 30.0))]))
            hold = round(float(rng.choice([0.02, 0.5, 1.0, 2.5, float(rng.uniform(0.01, 6.0))])), 6)
            prims.append(CandidatePrimitive(lane, speed, hold))
        plans.append(tuple(prims))
    return plans


def _arrays(o: Occupancy) -> tuple[np.ndarray, ...]:
    return (o.s_m, o.speed_mps, o.lane_lo, o.lane_hi, o.y_lo_m, o.y_hi_m)


def _same(a: Occupancy, b: Occupancy) -> bool:
    arrays = zip(_arrays(a), _arrays(b), strict=True)
    return (a.start_step, len(a), a.base) == (b.start_step, len(b), b.base) and all(
        x.dtype == y.dtype and np.array_equal(x, y) for x, y in arrays
    )


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_batch_occupancy_rows_are_bit_identical_to_plan_occupancy(dynamics):
    rng = np.random.default_rng(7)
    for _ in range(150):
        plans = _random_plans(rng, int(rng.integers(1, 14)))
        x0, lane0, v0 = float(rng.uniform(0, 500)), int(rng.integers(1, 5)), float(rng.uniform(0, 25))
        t0 = int(rng.integers(0, 200)) * DT
        batch = plan_occupancy_batch(plans, x0, lane0, v0, t0, DT, dynamics)
        for i, prims in enumerate(plans):
            single = plan_occupancy(Plan.model_construct(primitives=prims), x0, lane0, v0, t0, DT, dynamics)
            assert _same(single, batch.row(i)), prims


def _traffic(rng: np.random.Generator, first: int, last: int, x0: float) -> Traffic:
    predictions, held = [], set()
    for k in range(int(rng.integers(0, 12))):
        lane = int(rng.integers(1, 5))
        x = x0 + float(rng.uniform(-40, 60))
        speed = float(rng.uniform(0, 20))
        step = min(last, first + int(rng.choice([0, 0, 0, int(rng.integers(1, 60))])))  # some start later
        t = step * DT
        if rng.random() < 0.5:
            plan = Plan.model_construct(primitives=_random_plans(rng, 1)[0])
            occ = plan_occupancy(plan, x, lane, speed, t, DT)
            source = "plan"
        else:
            y = (lane - 1) * 4.0 + float(rng.choice([0.0, 0.0, 1.3, -2.1]))
            bsm = BSM.model_construct(
                vehicle_id=f"O{k}", step=step, sim_time_s=t, x_m=x, y_m=y, speed_mps=speed, heading_rad=0.0, lane=lane
            )
            occ = state_occupancy(bsm, (last - step) * DT, DT, 4.0, 4)
            source = "state"
            if rng.random() < 0.5:
                held.add(f"O{k}")  # a side follower: taken behind the plan (SafetyRules), any lane and place
        predictions.append(Prediction(f"O{k}", occ.extended_to(last), source))
    return Traffic(predictions, first, last, held, float(rng.uniform(0, 15)))


def test_batch_conflict_check_equals_the_one_plan_check():
    rng = np.random.default_rng(11)
    rules = SafetyRules()
    checked = conflicting = held_decided = 0
    for _ in range(300):
        first = int(rng.integers(0, 100))
        x0, lane0, v0 = float(rng.uniform(0, 500)), int(rng.integers(1, 5)), float(rng.uniform(0, 20))
        plans = _random_plans(rng, int(rng.integers(1, 20)))
        batch = plan_occupancy_batch(plans, x0, lane0, v0, first * DT, DT)
        # sometimes the window ends before the longest plan does
        last = first + int(batch.lengths.max()) - 1 - int(rng.choice([0, 0, int(rng.integers(0, 40))]))
        traffic = _traffic(rng, first, max(first, last), x0)
        got = traffic.conflicting_batch(batch, rules)
        for i in range(len(batch)):
            want = traffic.conflicting(batch.row(i), rules)
            assert got[i] == want
            held_decided += want != _unheld(traffic).conflicting(batch.row(i), rules)
            checked += 1
            conflicting += bool(want[0])
    assert conflicting > checked // 10  # the cases exercise conflicts, not only clear roads
    assert held_decided > checked // 20  # ... and pairs whose answer the held rows change


def _unheld(traffic: Traffic) -> Traffic:
    """The same traffic with no held row (every vehicle at its constant-speed or plan prediction)."""
    plain = traffic.subset(np.ones(len(traffic), dtype=bool))
    plain.held = np.zeros_like(traffic.held)
    return plain


def test_plan_form_ok_agrees_with_plan_form_reasons():
    from mec_arbiter.domain.context import ArbiterLimits, ArbitrationContext, StartState
    from mec_arbiter.domain.validator import plan_form_ok, plan_form_reasons
    from mindcavs_proto import Intent, IntentRequest, RoadSpec
    from mindcavs_proto.intent import Constraints

    rng = np.random.default_rng(5)
    limits = ArbiterLimits()
    odd = [float("nan"), float("inf"), -1.0, 0.0, 1e-9]
    agree = {True: 0, False: 0}
    for _ in range(6000):
        road = RoadSpec(
            lanes_count=int(rng.integers(2, 5)), length_m=5000.0, speed_limit_mps=float(rng.choice([13.9, 30.0]))
        )
        context = ArbitrationContext(run_id="r", road=road, dt_s=DT, decided_step=0, effective_step=0)
        intent = Intent.model_construct(
            goal="keep lane",
            maneuver="keep_lane",
            horizon_s=float(rng.choice([5.0, 12.0, 30.0])),
            constraints=Constraints(
                max_speed_mps=float(rng.choice([12.0, 20.0, 40.0])), max_accel_mps2=float(rng.uniform(0.5, 4))
            ),
        )
        request = IntentRequest.model_construct(intent=intent)
        prims = list(_random_plans(rng, 1)[0])
        if rng.random() < 0.5:  # mostly feasible: the start lane, one-lane steps, gentle speeds
            lane = int(rng.integers(1, 5))
            prims = [CandidatePrimitive(lane, 11.0, 2.0)] + [
                CandidatePrimitive(max(1, lane - (i % 2)), float(rng.uniform(9, 14)), float(rng.uniform(1, 4)))
                for i in range(int(rng.integers(0, 4)))
            ]
        if rng.random() < 0.2:
            k = int(rng.integers(0, len(prims)))
            p = prims[k]
            prims[k] = (
                CandidatePrimitive(p.target_lane, float(rng.choice(odd)), p.hold_s)
                if rng.random() < 0.5
                else (CandidatePrimitive(p.target_lane, p.speed_mps, float(rng.choice(odd))))
            )
        prims = tuple(prims)
        start = StartState(
            0, 0.0, float(rng.choice([100.0, 100.0, float("nan")])), int(rng.integers(1, 5)), float(rng.uniform(0, 20))
        )
        extension_s = float(rng.choice([0.0, 10.0]))
        plan = Plan.model_construct(primitives=prims)
        want = not plan_form_reasons(request, plan, start, context, limits, horizon_extension_s=extension_s)
        assert plan_form_ok(request, prims, start, context, limits, horizon_extension_s=extension_s) == want, prims
        agree[want] += 1
    assert min(agree.values()) > 300  # both answers are well represented
