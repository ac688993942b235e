"""Plan execution on the step grid."""

from __future__ import annotations

import pytest
from mindcavs_proto import Plan, PlanPrimitive
from vehicle_agent.domain.executor import PlanExecutor


def _plan(*holds: float) -> Plan:
    return Plan(
        primitives=tuple(PlanPrimitive(target_lane=i + 1, speed_mps=10.0 + i, hold_s=h) for i, h in enumerate(holds))
    )


def test_primitive_boundaries_fall_on_exact_steps():
    ex = PlanExecutor(_plan(4.0, 4.0, 2.0), start_step=10, dt_s=0.1)
    assert ex.primitive_start_steps == (10, 50, 90)
    assert ex.end_step == 110
    assert ex.targets(9) is None
    assert ex.targets(10) == (1, 10.0)
    assert ex.targets(49) == (1, 10.0)
    assert ex.targets(50) == (2, 11.0)
    assert ex.targets(89) == (2, 11.0)
    assert ex.targets(90) == (3, 12.0)
    assert ex.targets(109) == (3, 12.0)
    assert ex.targets(110) is None


def test_cumulative_rounding_does_not_drift():
    # 0.3 s holds: ten of them must end exactly 30 steps later, whatever the float sums look like
    ex = PlanExecutor(_plan(*([0.3] * 10)), start_step=0, dt_s=0.1)
    assert ex.primitive_start_steps == tuple(range(0, 30, 3))
    assert ex.end_step == 30


def test_done_and_remaining_time():
    ex = PlanExecutor(_plan(1.0, 0.5), start_step=5, dt_s=0.1)
    assert not ex.done(19)
    assert ex.done(20)
    assert ex.remaining_s(0) == pytest.approx(1.5)  # not started yet: the whole plan
    assert ex.remaining_s(5) == pytest.approx(1.5)
    assert ex.remaining_s(15) == pytest.approx(0.5)
    assert ex.remaining_s(25) == 0.0


def test_remaining_primitives():
    ex = PlanExecutor(_plan(1.0, 1.0, 1.0), start_step=0, dt_s=0.1)
    assert [p.target_lane for p in ex.remaining_primitives(15)] == [2, 3]
    assert ex.remaining_primitives(30) == ()


def test_non_positive_dt_is_refused():
    with pytest.raises(ValueError):
        PlanExecutor(_plan(1.0), start_step=0, dt_s=0.0)


def test_a_lane_change_is_due_from_the_lead_before_its_primitive_until_the_vehicle_is_in_its_lane():
    # lanes 1 (steps 10-49), 2 (50-89), 3 (90-109): signalled 30 steps ahead
    ex = PlanExecutor(_plan(4.0, 4.0, 2.0), start_step=10, dt_s=0.1)
    assert ex.lane_change_due(19, lane=1, within_steps=30) == 0  # 31 steps before the change
    assert ex.lane_change_due(20, lane=1, within_steps=30) == 1
    assert ex.lane_change_due(55, lane=1, within_steps=30) == 1  # due and still in lane 1 (held back)
    assert ex.lane_change_due(55, lane=2, within_steps=30) == 0  # done; the next change is 35 steps away
    assert ex.lane_change_due(60, lane=2, within_steps=30) == 1
    assert ex.lane_change_due(95, lane=4, within_steps=30) == -1  # off its plan's lane, on the other side
    assert ex.lane_change_due(110, lane=1, within_steps=30) == 0  # the plan is over
