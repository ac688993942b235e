"""Goal conditions of a scenario's vehicles, evaluated on one telemetry frame (paper §VII-C)."""

from __future__ import annotations

from mindcavs_proto import KeepLaneGoal, ReachLaneGoal, ScenarioSpec, TakeExitGoal, TelemetryFrame


def vehicle_goal_satisfied(scenario: ScenarioSpec, vehicle_id: str, frame: TelemetryFrame) -> bool:
    """Whether one vehicle's goal holds in `frame`.

    reach_lane: its reported lane is the goal lane; take_exit: it is in the exit lane (`road.exit_lane`);
    keep_lane: always. A vehicle that the frame does not contain has not reached a lane or exit goal.
    An exit taken after the goal's deadline (`within_s`, from the run's start) does not count: the
    route was missed, so the run goes on to its timeout and is not completed.
    Raises KeyError if the scenario has no such vehicle.
    """
    goal = scenario.vehicle(vehicle_id).goal
    if isinstance(goal, KeepLaneGoal):
        return True
    lane = next((v.lane for v in frame.vehicles if v.vehicle_id == vehicle_id), None)
    if lane is None:
        return False
    if isinstance(goal, ReachLaneGoal):
        return lane == goal.target_lane(scenario.road.lanes_count)
    if isinstance(goal, TakeExitGoal):
        in_time = goal.within_s is None or frame.sim_time_s <= goal.within_s + 1e-9
        return in_time and scenario.road.exit_lane is not None and lane == scenario.road.exit_lane
    raise TypeError(f"unknown goal kind {goal!r}")


def all_goals_satisfied(scenario: ScenarioSpec, frame: TelemetryFrame) -> bool:
    """Whether every target vehicle (`scenario.target_vehicle_ids`) satisfies its goal in `frame`."""
    return all(vehicle_goal_satisfied(scenario, vid, frame) for vid in scenario.target_vehicle_ids)
