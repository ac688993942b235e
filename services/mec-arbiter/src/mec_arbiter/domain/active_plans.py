"""D, the MEC's in-memory table of active approved plans (one per vehicle) and of rejected requests (Alg. 1)."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from mindcavs_proto import ActivePlan, IntentRequest

from .occupancy import Occupancy

MAX_REJECTIONS = 10_000  # keep memory bounded on long runs; rejections are in the audit stream anyway


@dataclass(frozen=True)
class Rejection:
    """What D remembers about a rejected request."""

    vehicle_id: str
    request_id: str
    step: int
    sim_time_s: float
    reason: str


class ActivePlans:
    """D: at most one active plan per vehicle, dropped once past its end step."""

    def __init__(self, dt_s: float = 0.1) -> None:
        self.dt_s = dt_s
        self._plans: dict[str, ActivePlan] = {}
        self._end_steps: dict[str, int] = {}
        self._occupancies: dict[str, Occupancy] = {}
        self._rejections: deque[Rejection] = deque(maxlen=MAX_REJECTIONS)

    def __len__(self) -> int:
        return len(self._plans)

    def __contains__(self, vehicle_id: object) -> bool:
        return vehicle_id in self._plans

    def add(self, plan: ActivePlan, end_step: int | None = None, occupancy: Occupancy | None = None) -> None:
        """Make `plan` the vehicle's active plan (replacing its previous one) until `end_step` inclusive.

        `end_step` defaults to the start step plus the plan's duration; pass the occupancy's end when a
        lane change runs past the last primitive.
        """
        if end_step is None:
            end_step = plan.start_step + int(round(plan.plan.duration_s / self.dt_s + 1e-9))
        self._plans[plan.vehicle_id] = plan
        self._end_steps[plan.vehicle_id] = end_step
        if occupancy is not None:
            self._occupancies[plan.vehicle_id] = occupancy
        else:
            self._occupancies.pop(plan.vehicle_id, None)

    def get(self, vehicle_id: str) -> ActivePlan | None:
        return self._plans.get(vehicle_id)

    def end_step(self, vehicle_id: str) -> int | None:
        return self._end_steps.get(vehicle_id)

    def expire(self, step: int) -> tuple[ActivePlan, ...]:
        """Drop the plans that ended before `step`; returns them."""
        done = sorted(v for v, end in self._end_steps.items() if end < step)
        return tuple(self._pop(v) for v in done)

    def drop_vehicle(self, vehicle_id: str) -> ActivePlan | None:
        """Forget a vehicle's plan (it left the coverage region); returns it, if it had one."""
        return self._pop(vehicle_id) if vehicle_id in self._plans else None

    def occupancies(self) -> dict[str, Occupancy]:
        """Cached occupancies of the active plans, by vehicle id (a cache: may lack some)."""
        return dict(self._occupancies)

    def plans_by_vehicle(self) -> Mapping[str, ActivePlan]:
        """A read-only live view of the active plans by vehicle id (no copy: read it before D changes)."""
        return MappingProxyType(self._plans)

    def end_steps_by_vehicle(self) -> Mapping[str, int]:
        """A read-only live view of each active plan's last step (no copy)."""
        return MappingProxyType(self._end_steps)

    def occupancies_by_vehicle(self) -> Mapping[str, Occupancy]:
        """A read-only live view of `occupancies()` (no copy)."""
        return MappingProxyType(self._occupancies)

    def record_rejection(self, request: IntentRequest, reason: str) -> Rejection:
        rejection = Rejection(request.vehicle_id, request.request_id, request.step, request.sim_time_s, reason)
        self._rejections.append(rejection)
        return rejection

    def restore_rejection(self, rejection: Rejection) -> None:
        self._rejections.append(rejection)

    @property
    def rejections(self) -> tuple[Rejection, ...]:
        return tuple(self._rejections)

    def snapshot(self) -> tuple[ActivePlan, ...]:
        """Active plans sorted by vehicle id (what an audit record's context holds)."""
        return tuple(self._plans[v] for v in sorted(self._plans))

    def clear(self) -> None:
        self._plans.clear()
        self._end_steps.clear()
        self._occupancies.clear()
        self._rejections.clear()

    def _pop(self, vehicle_id: str) -> ActivePlan:
        self._end_steps.pop(vehicle_id, None)
        self._occupancies.pop(vehicle_id, None)
        return self._plans.pop(vehicle_id)
