"""Builders for the vehicle-agent unit tests: roads, BSMs, observations and arbiter decisions."""

from __future__ import annotations

import pytest
from mindcavs_proto import (
    BSM,
    AckDecision,
    ExitSpec,
    NackDecision,
    Plan,
    PlanDecision,
    RoadSpec,
    ValidatorVerdict,
)
from vehicle_agent.domain.perception import observe

SPEED_40_KMH = 40 / 3.6


class Builders:
    """Small factories so each test states only what matters to it."""

    road4 = RoadSpec(lanes_count=4, lane_width_m=4.0, speed_limit_mps=13.8889)
    road4_exit = RoadSpec(
        lanes_count=4, lane_width_m=4.0, speed_limit_mps=13.8889, exit=ExitSpec(start_x_m=400.0, length_m=200.0)
    )

    @staticmethod
    def bsm(
        vehicle_id: str,
        x_m: float,
        lane: int,
        speed_mps: float = SPEED_40_KMH,
        *,
        y_m: float | None = None,
        step: int = 0,
        lane_width_m: float = 4.0,
    ) -> BSM:
        return BSM(
            vehicle_id=vehicle_id,
            step=step,
            sim_time_s=round(step * 0.1, 6),
            x_m=x_m,
            y_m=(lane - 1) * lane_width_m if y_m is None else y_m,
            speed_mps=speed_mps,
            heading_rad=0.0,
            lane=lane,
        )

    @classmethod
    def obs(cls, ego_id: str, bsms: list[BSM], road: RoadSpec | None = None, step: int = 0):
        return observe(ego_id, bsms, road or cls.road4, step, round(step * 0.1, 6))

    @classmethod
    def s1(cls, step: int = 0):
        """S1's start: V1 in Lane 1 at x = 56, V2 in Lane 2 at x = 50, both 40 km/h."""
        return [cls.bsm("V1", 56.0, 1, step=step), cls.bsm("V2", 50.0, 2, step=step)]

    @staticmethod
    def decision(
        kind: str,
        request_id: str,
        *,
        run_id: str = "run",
        vehicle_id: str = "V1",
        decided_step: int,
        effective_step: int,
        latency_s: float = 0.3,
        plan: Plan | None = None,
        conflicts_with: tuple[str, ...] = (),
    ):
        common = dict(
            request_id=request_id,
            run_id=run_id,
            vehicle_id=vehicle_id,
            mec_id="mec-1",
            decided_step=decided_step,
            effective_step=effective_step,
            modelled_latency_s=latency_s,
            rationale="test",
            reasoner="test",
        )
        if kind == "ACK":
            return AckDecision(verdict=ValidatorVerdict(ok=True), approved_plan=plan, **common)
        if kind == "PLAN":
            return PlanDecision(verdict=ValidatorVerdict(ok=True), approved_plan=plan, **common)
        return NackDecision(verdict=ValidatorVerdict(ok=False, reasons=("conflict",), conflicts_with=conflicts_with),
                            **common)


@pytest.fixture
def mk() -> type[Builders]:
    """The builders."""
    return Builders
