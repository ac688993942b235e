"""Joint revision redoes only the yielder's traffic row: the same traffic and decisions as building it afresh."""

from __future__ import annotations

import numpy as np
import pytest
from mec_arbiter.domain import joint as joint_module
from mec_arbiter.domain.occupancy import Occupancy
from mec_arbiter.domain.traffic import Prediction, Traffic, pack
from mec_arbiter.domain.validator import build_traffic

from .test_arbiter_joint_prune import _decisions

FIRST, LAST = 10, 40


def _occupancy(start_step: int, x_m: float, speed_mps: float, lane: int, samples: int = 60) -> Occupancy:
    s = x_m + speed_mps * 0.1 * np.arange(samples)
    lanes = np.full(samples, lane, dtype=np.int64)
    y = (lanes - 1) * 4.0
    return Occupancy(start_step, 0.1, s, np.full(samples, speed_mps), lanes, lanes.copy(), y, y.copy())


def _prediction(vehicle_id: str, occ: Occupancy, source: str = "plan", packed: bool = True) -> Prediction:
    return Prediction(vehicle_id, occ, source, pack(occ) if packed else None)


def _arrays(traffic: Traffic) -> tuple:
    names = ("s", "v", "llo", "lhi", "ylo", "yhi", "valid_from")
    return (traffic.ids, traffic.sources, *((getattr(traffic, n).dtype.str, getattr(traffic, n).tobytes())
                                             for n in names))


@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize(
    ("changed", "start_step"),
    [("B", 0), ("B", 25), ("A0", 0), ("C", 5), ("Z", 30), ("0", 0)],  # replace, insert first/middle/last
)
def test_with_row_is_the_traffic_built_afresh(changed: str, start_step: int, packed: bool) -> None:
    others = [
        _prediction("A", _occupancy(0, 10.0, 10.0, 1), packed=packed),
        _prediction("B", _occupancy(0, 30.0, 12.0, 2), "state", packed=packed),
        _prediction("D", _occupancy(0, 50.0, 9.0, 3), packed=packed),
    ]
    new = _prediction(changed, _occupancy(start_step, 22.0, 7.5, 2, samples=20), packed=packed)
    before = Traffic(others, FIRST, LAST)
    after = sorted([p for p in others if p.vehicle_id != changed] + [new], key=lambda p: p.vehicle_id)
    assert _arrays(before.with_row(changed, new)) == _arrays(Traffic(after, FIRST, LAST))
    without = [p for p in others if p.vehicle_id != changed]
    assert _arrays(before.with_row(changed, None)) == _arrays(Traffic(without, FIRST, LAST))


def test_with_row_into_and_out_of_an_empty_traffic() -> None:
    new = _prediction("A", _occupancy(0, 10.0, 10.0, 1))
    empty = Traffic([], FIRST, LAST)
    assert _arrays(empty.with_row("A", new)) == _arrays(Traffic([new], FIRST, LAST))
    assert _arrays(Traffic([new], FIRST, LAST).with_row("A", None)) == _arrays(empty)
    assert empty.with_row("A", None) is empty


def test_joint_revision_decides_the_same_with_the_traffic_built_afresh(monkeypatch) -> None:
    def afresh(self, context, vehicle_id):
        return lambda first, last, s_range: build_traffic(context, self.limits, self.exclude, first, last,
                                                          s_range=s_range)

    patched = _decisions(40, 30, 3)
    monkeypatch.setattr(joint_module._TrafficAround, "for_change", afresh)
    assert patched == _decisions(40, 30, 3)
    assert any("joint revision" in decision for decision in patched)


@pytest.mark.parametrize(("changed", "x_m"), [("B", 24.0), ("B", 300.0), ("C", 26.0), ("A0", 12.0), ("D", None)])
def test_batch_check_of_a_with_row_traffic_is_that_of_the_traffic_built_afresh(changed: str, x_m: float | None):
    from mec_arbiter.domain.occupancy import DEFAULT_DYNAMICS, plan_occupancy_batch
    from mec_arbiter.domain.revision import CandidatePrimitive as P
    from mec_arbiter.domain.traffic import SafetyRules

    others = [
        _prediction("A", _occupancy(0, 12.0, 10.0, 1)),
        _prediction("B", _occupancy(0, 33.0, 12.0, 2), "state"),
        _prediction("D", _occupancy(0, 40.0, 9.0, 3)),
    ]
    plans = [(P(2, 10.0, 2.0),), (P(1, 10.0, 1.0), P(2, 12.0, 2.0)), (P(3, 8.0, 2.5),), (P(1, 11.0, 3.0),)]
    batch = plan_occupancy_batch(plans, 20.0, 1, 10.0, FIRST * 0.1, 0.1, DEFAULT_DYNAMICS)
    rules = SafetyRules()
    before = Traffic(others, FIRST, LAST)
    new = None if x_m is None else _prediction(changed, _occupancy(0, x_m, 8.0, 2))
    after = sorted([p for p in others if p.vehicle_id != changed] + ([new] if new else []), key=lambda p: p.vehicle_id)
    afresh = Traffic(after, FIRST, LAST).conflicting_batch(batch, rules)
    assert any(ids for ids, _ in afresh)
    for _ in range(2):  # the second time from the answers kept for `before`
        assert before.with_row(changed, new).conflicting_batch(batch, rules) == afresh
