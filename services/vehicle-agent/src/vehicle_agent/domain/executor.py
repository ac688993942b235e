"""Plan execution on the step grid: which primitive is active at a given simulation step."""

from __future__ import annotations

import bisect

from mindcavs_proto import Plan, PlanPrimitive

_EPS = 1e-9


class PlanExecutor:
    """Runs an approved plan from `start_step`: primitive i is active on steps [start + b_i, start + b_{i+1}).

    Boundaries b_i are the cumulative hold times rounded to whole steps (cumulative, so rounding never
    drifts across primitives; a primitive shorter than half a step gets no step at all). The arbiter's
    occupancy model uses the same grid, so vehicle and validator agree on when each primitive runs.
    """

    def __init__(self, plan: Plan, start_step: int, dt_s: float) -> None:
        if dt_s <= 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.plan = plan
        self.start_step = start_step
        self.dt_s = dt_s
        cumulative_s = 0.0
        bounds = [start_step]
        for primitive in plan.primitives:
            cumulative_s += primitive.hold_s
            bounds.append(start_step + int(round(cumulative_s / dt_s + _EPS)))
        self._bounds = bounds

    @property
    def end_step(self) -> int:
        """First step after the plan (no primitive is active from here on)."""
        return self._bounds[-1]

    @property
    def primitive_start_steps(self) -> tuple[int, ...]:
        """Step at which each primitive becomes active."""
        return tuple(self._bounds[:-1])

    def primitive_index(self, step: int) -> int | None:
        """Index of the primitive active at `step`, None before the start or after the end."""
        if step < self.start_step or step >= self.end_step:
            return None
        # Rightmost boundary <= step; zero-length primitives share a boundary and are skipped over
        return bisect.bisect_right(self._bounds, step) - 1

    def primitive(self, step: int) -> PlanPrimitive | None:
        """The primitive active at `step`, or None."""
        index = self.primitive_index(step)
        return None if index is None else self.plan.primitives[index]

    def targets(self, step: int) -> tuple[int, float] | None:
        """(target_lane, speed_mps) of the primitive active at `step`; None before the start or after the end."""
        primitive = self.primitive(step)
        return None if primitive is None else (primitive.target_lane, primitive.speed_mps)

    def started(self, step: int) -> bool:
        """Whether the plan has begun by `step`."""
        return step >= self.start_step

    def done(self, step: int) -> bool:
        """Whether the whole plan lies before `step`."""
        return step >= self.end_step

    def remaining_s(self, step: int) -> float:
        """Plan time left at `step` (the full duration before the start, 0 after the end)."""
        return max(0, self.end_step - max(step, self.start_step)) * self.dt_s

    def remaining_primitives(self, step: int) -> tuple[PlanPrimitive, ...]:
        """The active primitive and those after it (all of them before the start, none after the end)."""
        if step < self.start_step:
            return self.plan.primitives
        index = self.primitive_index(step)
        return () if index is None else self.plan.primitives[index:]

    def lane_change_due(self, step: int, lane: int, within_steps: int) -> int:
        """Direction (+1 / -1) of the first lane change from `lane` the plan makes at `step` or within
        `within_steps` after it, else 0 (a change is due while a primitive of another lane is active or starts)."""
        if self.done(step):
            return 0
        for begin, end, primitive in zip(self._bounds, self._bounds[1:], self.plan.primitives, strict=False):
            if end <= step or begin == end:
                continue  # over, or given no step at all
            if begin > step + within_steps:
                return 0
            if primitive.target_lane != lane:
                return 1 if primitive.target_lane > lane else -1
        return 0
