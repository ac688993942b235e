"""Joint revision decides the same with and without skipping the blockers whose yield cannot help."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain import ArbiterLimits, RulesReasoner
from mec_arbiter.domain import joint as joint_module
from mec_arbiter.service import ArbiterService
from mindcavs_proto import BSM, ActivePlan, Plan, PlanPrimitive, RunInfo, Tick

from mindcavs.commands.bench_arbiter import SPEED_MPS, _request, _scenario


def _decisions(n_plans: int, requests: int, seed: int) -> list[str]:
    """The `bench arbiter` compute workload: a dense road of approved plans, a newcomer asking to change lanes."""
    spec = _scenario(n_plans)
    run = RunInfo(run_id="prune", scenario=spec, mode="mind", seed=seed)
    arb = ArbiterService("t", RulesReasoner(), ArbiterLimits(), "t", keep_replay=False)
    arb.start_run(run)
    rng = np.random.default_rng(seed)
    bsms = tuple(
        BSM(vehicle_id=v.vehicle_id, step=1, sim_time_s=0.1, x_m=v.x_m, y_m=(v.lane - 1) * 4.0,
            speed_mps=v.speed_mps, heading_rad=0.0, lane=v.lane, connected=bool(rng.random() < 0.8))
        for v in spec.vehicles
    )  # fmt: skip
    arb.on_tick(Tick(run_id=run.run_id, step=1, sim_time_s=0.1, bsms=bsms))
    for v in spec.vehicles:
        target = int(np.clip(v.lane + rng.choice([-1, 0, 0, 1]), 1, 4))
        plan = Plan(primitives=(PlanPrimitive(target_lane=target, speed_mps=SPEED_MPS, hold_s=2.5),
                                PlanPrimitive(target_lane=target, speed_mps=SPEED_MPS, hold_s=5.0)))  # fmt: skip
        arb.restore(ActivePlan(vehicle_id=v.vehicle_id, request_id=f"{v.vehicle_id}-0", plan=plan, start_step=1,
                               start_sim_time_s=0.1, start_x_m=v.x_m, start_lane=v.lane, start_speed_mps=v.speed_mps),
                    end_step=76)  # fmt: skip
    x_max = max(v.x_m for v in spec.vehicles)
    out = []
    for i in range(requests):
        lane = int(rng.integers(1, 5))
        goal = int(rng.integers(1, 5))
        goal = lane % 4 + 1 if goal == lane else goal
        step = 1 if goal > lane else -1
        req = _request("R", lane, float(rng.uniform(20.0, x_max)), list(range(lane + step, goal + step, step)), 0,
                       run.run_id, f"R-{i}")  # fmt: skip
        (outcome,) = list(arb.decide_iter([req], decided_step=1))
        out.append(outcome.decision.model_dump_json())
        arb.db.drop_vehicle("R")
    return out


@pytest.mark.parametrize(("n_plans", "seed"), [(12, 1), (40, 2)])
def test_skipping_helpless_blockers_changes_no_decision(monkeypatch, n_plans: int, seed: int) -> None:
    skipped: list[int] = []
    real = joint_module._helpless

    def counting(*args):
        found = real(*args)
        skipped.append(len(found))
        return found

    monkeypatch.setattr(joint_module, "_helpless", counting)
    pruned = _decisions(n_plans, 40, seed)
    monkeypatch.setattr(joint_module, "_helpless", lambda *args: frozenset())
    full = _decisions(n_plans, 40, seed)
    assert pruned == full
    # Every request here changes lanes: gap-aligned candidates are read off the traffic a yield changes, so no
    # blocker of such a request may be skipped (skipping them turned PLANs into NACKs in the golden set)
    assert sum(skipped) == 0
    assert any("joint revision" in decision for decision in full)
