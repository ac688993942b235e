"""The compiled conflict kernel gives exactly the numpy reference's answers, on random plans and traffic."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mec_arbiter.domain.occupancy import plan_occupancy_batch, plan_occupancy_batch_reference
from mec_arbiter.domain.traffic import SafetyRules

from .test_arbiter_batch_search import DT, DYNAMICS, _random_plans, _traffic

RULES = (SafetyRules(), SafetyRules(d_safe_m=8.0, min_headway_s=1.5, vehicle_length_m=4.5, margin_m=0.0))


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rules=st.sampled_from(RULES), packed=st.booleans())
def test_compiled_batch_check_equals_the_reference(seed: int, rules: SafetyRules, packed: bool) -> None:
    rng = np.random.default_rng(seed)
    first = int(rng.integers(0, 100))
    x0, lane0, v0 = float(rng.uniform(0, 500)), int(rng.integers(1, 5)), float(rng.uniform(0, 20))
    batch = plan_occupancy_batch(_random_plans(rng, int(rng.integers(1, 20))), x0, lane0, v0, first * DT, DT)
    last = first + int(batch.lengths.max()) - 1 - int(rng.choice([0, 0, int(rng.integers(0, 40))]))
    traffic = _traffic(rng, first, max(first, last), x0)
    if packed and len(traffic):  # the vehicles right beside the requester's start: pre-existing conflicts (grace)
        traffic.s[:, :] -= traffic.s[:, :1] - x0 - rng.uniform(-6.0, 6.0, (len(traffic), 1))
    assert traffic.conflicting_batch(batch, rules) == traffic.conflicting_batch_reference(batch, rules)


def test_the_random_cases_reach_every_branch() -> None:
    """Conflicts, clear pairs and conflicts after the first sample all occur (else the comparison proves little)."""
    rng = np.random.default_rng(5)
    seen = {"hit": 0, "clear": 0, "late hit": 0}
    for _ in range(200):
        first = int(rng.integers(0, 100))
        x0, lane0, v0 = float(rng.uniform(0, 500)), int(rng.integers(1, 5)), float(rng.uniform(0, 20))
        batch = plan_occupancy_batch(_random_plans(rng, 6), x0, lane0, v0, first * DT, DT)
        traffic = _traffic(rng, first, first + int(batch.lengths.max()) - 1, x0)
        if not len(traffic):
            continue
        traffic.s[:, :] -= traffic.s[:, :1] - x0 - rng.uniform(-6.0, 6.0, (len(traffic), 1))
        got = traffic.conflicting_batch(batch, SafetyRules())
        assert got == traffic.conflicting_batch_reference(batch, SafetyRules())
        for ids, hit in got:
            seen["hit" if ids else "clear"] += 1
            seen["late hit"] += bool(ids) and hit is not None and hit > 0
    assert all(seen.values()), seen


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), wide=st.booleans())
def test_compiled_occupancy_batch_equals_the_reference(seed: int, wide: bool) -> None:
    """Every array of the batch, padding included, bit for bit (dtypes too)."""
    rng = np.random.default_rng(seed)
    dynamics = DYNAMICS[int(wide)]
    plans = _random_plans(rng, int(rng.integers(1, 14)))
    x0, lane0, v0 = float(rng.uniform(0, 500)), int(rng.integers(1, 5)), float(rng.uniform(0, 25))
    t0 = int(rng.integers(0, 200)) * DT
    got = plan_occupancy_batch(plans, x0, lane0, v0, t0, DT, dynamics)
    want = plan_occupancy_batch_reference(plans, x0, lane0, v0, t0, DT, dynamics)
    assert (got.start_step, got.dt_s, got.base) == (want.start_step, want.dt_s, want.base)
    for name in ("lengths", "s_m", "speed_mps", "lane_lo", "lane_hi", "y_lo_m", "y_hi_m"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), name  # bitwise: also the sign of zeros
