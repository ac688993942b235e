"""Isolated Autonomy baseline (paper §VI-B): greedy lane changes on local perception, no intent exchange."""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import Goal, Observation, RoadSpec, TakeExitGoal

from .lanes import (
    DEFAULT_GAP,
    LANE_CHANGE_S,
    GapCheck,
    GapParams,
    check_lane_change,
    exit_entry_window_m,
    lane_available,
)
from .longitudinal import DEFAULT_GOVERNOR, GovernorParams, governed_speed
from .planner import SPEED_ADJUST_MPS, goal_lane

LEVEL_M = 0.5  # [m] |dx| below which a neighbour counts as exactly level (the vehicle ids break the tie)


@dataclass(frozen=True)
class IAParams:
    """Local decision thresholds of the Isolated Autonomy policy."""

    gap: GapParams = DEFAULT_GAP
    # Once steering, a change is aborted (back to the old lane) only if the target lane becomes clearly unsafe:
    # the plain minimum gap with a short closing horizon, so the check does not flicker with the start check.
    abort_gap: GapParams = GapParams(margin_m=0.0, closing_horizon_s=1.0)
    speed_adjust_mps: float = SPEED_ADJUST_MPS
    settle_s: float = LANE_CHANGE_S  # a change counts as done once the lane is reported and this much time passed
    give_up_s: float = 2 * LANE_CHANGE_S  # a change the controller never completes is dropped after this
    abort_cooldown_s: float = 1.0  # no new change right after an abort (stops back-and-forth steering)
    governor: GovernorParams = DEFAULT_GOVERNOR


DEFAULT_IA = IAParams()


@dataclass(frozen=True)
class _LaneChange:
    from_lane: int
    to_lane: int
    start_s: float
    speed_mps: float


class IsolatedAutonomyPolicy:
    """One vehicle driving on its own perception only.

    Toward its goal it changes one lane at a time, greedily, whenever the local gap check into the next lane
    passes (bumper gaps ahead and behind there, with the closing speed over the change counted in). While the
    check fails it keeps its lane and drives SPEED_ADJUST_MPS faster (to pass a neighbour beside or behind) or
    slower (to drop behind one ahead) to find a gap; exactly level neighbours are told apart by vehicle id so
    two vehicles never mirror each other for ever. Speed always passes through the shared governor. An exit is
    entered only once the whole body is beside the exit lane and the change can end before it does.
    """

    def __init__(self, vehicle_id: str, goal: Goal, road: RoadSpec, params: IAParams = DEFAULT_IA) -> None:
        self.vehicle_id = vehicle_id
        self.goal = goal
        self.road = road
        self.params = params
        self.lane_changes = 0
        self.aborts = 0
        self._cruise_mps: float | None = None
        self._change: _LaneChange | None = None
        self._seek_mps: float | None = None
        self._cooldown_until_s = float("-inf")

    def reset(self) -> None:
        """Forget everything from a previous run."""
        self.lane_changes = 0
        self.aborts = 0
        self._cruise_mps = None
        self._change = None
        self._seek_mps = None
        self._cooldown_until_s = float("-inf")

    @property
    def cruise_speed_mps(self) -> float | None:
        """The speed the vehicle keeps when nothing else matters: its first observed speed, within the limit."""
        return self._cruise_mps

    def act(self, obs: Observation) -> tuple[int, float]:
        """(target_lane, target_speed_mps) for this step."""
        if self._cruise_mps is None:
            self._cruise_mps = min(self.road.speed_limit_mps, max(0.0, obs.speed_mps))
        cruise = self._cruise_mps
        now_s = obs.sim_time_s

        if self._change is not None:
            command = self._continue_change(obs, now_s)
            if command is not None:
                return command

        wanted = goal_lane(self.goal, self.road)
        if wanted is None or wanted == obs.lane:
            self._seek_mps = None
            return obs.lane, self._speed(obs, cruise)
        next_lane = obs.lane + (1 if wanted > obs.lane else -1)
        if now_s < self._cooldown_until_s or not self._may_enter(next_lane, obs):
            self._seek_mps = None
            return obs.lane, self._speed(obs, cruise)

        check = check_lane_change(obs, next_lane, self.road, self.params.gap)
        if check.ok:
            # Hold the speed the gap was found at through the change (a sped-up pass keeps opening the gap)
            speed = self._seek_mps if self._seek_mps is not None else cruise
            self._seek_mps = None
            self._change = _LaneChange(obs.lane, next_lane, now_s, speed)
            self.lane_changes += 1
            return next_lane, self._speed(obs, speed, next_lane)
        self._seek_mps = self._seek_speed(obs, check, cruise)
        return obs.lane, self._speed(obs, self._seek_mps)

    def _continue_change(self, obs: Observation, now_s: float) -> tuple[int, float] | None:
        change = self._change
        assert change is not None
        elapsed_s = now_s - change.start_s
        if (obs.lane == change.to_lane and elapsed_s >= self.params.settle_s) or elapsed_s >= self.params.give_up_s:
            self._change = None
            return None
        unsafe = not check_lane_change(obs, change.to_lane, self.road, self.params.abort_gap).ok
        if obs.lane != change.to_lane and unsafe:
            # Not across yet and the target lane turned unsafe (someone closed in): go back
            self._change = None
            self.aborts += 1
            self._cooldown_until_s = now_s + self.params.abort_cooldown_s
            return change.from_lane, self._speed(obs, self._cruise_mps or 0.0, change.from_lane)
        return change.to_lane, self._speed(obs, change.speed_mps, change.to_lane)

    def _may_enter(self, lane: int, obs: Observation) -> bool:
        if not lane_available(lane, obs.x_m, self.road):
            return False
        if isinstance(self.goal, TakeExitGoal) and lane == self.road.exit_lane:
            window = exit_entry_window_m(self.road)
            assert window is not None
            return obs.x_m + obs.speed_mps * LANE_CHANGE_S <= window[1]  # the change must end beside the exit lane
        return True

    def _seek_speed(self, obs: Observation, check: GapCheck, cruise: float) -> float:
        """Faster or slower than cruise, whichever opens the blocked gap; cruise when that cannot help."""
        faster = min(self.road.speed_limit_mps, cruise + self.params.speed_adjust_mps)
        slower = max(0.0, cruise - self.params.speed_adjust_mps)
        blockers = [n for n, ok in ((check.front, check.front_ok), (check.rear, check.rear_ok)) if n and not ok]
        if not blockers:
            return cruise
        nearest = min(blockers, key=lambda n: (abs(n.dx_m), n.vehicle_id))
        if abs(nearest.dx_m) < LEVEL_M:
            go_faster = self.vehicle_id < nearest.vehicle_id
        else:
            go_faster = not nearest.ahead
        if go_faster and faster - cruise < 0.5:
            go_faster = False  # already at the limit: let the other one pass instead
        return faster if go_faster else slower

    def _speed(self, obs: Observation, desired_mps: float, target_lane: int | None = None) -> float:
        return governed_speed(obs, self.road, desired_mps, target_lane, params=self.params.governor)
