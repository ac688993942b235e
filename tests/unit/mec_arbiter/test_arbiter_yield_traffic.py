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
