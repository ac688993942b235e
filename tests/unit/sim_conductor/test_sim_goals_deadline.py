"""Goal deadlines: an exit taken after `within_s` does not satisfy a take_exit goal."""

from __future__ import annotations

from mindcavs_proto import TelemetryFrame, VehicleTelemetry, load_scenario
from sim_conductor.domain.goals import vehicle_goal_satisfied


def _frame(t_s: float, lane: int) -> TelemetryFrame:
    v1 = VehicleTelemetry(vehicle_id="V1", x_m=450, y_m=16, speed_mps=11, lane=lane, heading_rad=0)
    return TelemetryFrame(step=int(t_s * 10), sim_time_s=t_s, vehicles=(v1,))


def test_exit_before_deadline_counts_and_after_does_not():
    s3 = load_scenario("S3")
    assert s3.vehicle("V1").goal.within_s == 60.0
    assert vehicle_goal_satisfied(s3, "V1", _frame(59.9, 5))
    assert not vehicle_goal_satisfied(s3, "V1", _frame(60.1, 5))
    assert not vehicle_goal_satisfied(s3, "V1", _frame(30.0, 4))
