"""Arbiter core: lexicographic priority (emergency, then submission time, then vehicle id)."""

from __future__ import annotations

import itertools

from mec_arbiter.domain import in_priority_order, priority_key

V = 11.1111


def test_priority_key_is_class_then_time_then_id(build):
    p = build.plan((1, V, 4.0))
    assert priority_key(build.request("V7", p, 1, 0.0, sim_time_s=2.5)) == (1, 2.5, "V7")
    assert priority_key(build.request("V7", p, 1, 0.0, sim_time_s=2.5, emergency=True)) == (0, 2.5, "V7")


def test_order_is_emergency_first_then_time_then_id_regardless_of_input_order(build):
    p = build.plan((1, V, 4.0))
    requests = [
        build.request("V1", p, 1, 0.0, sim_time_s=2.0),
        build.request("V3", p, 1, 0.0, sim_time_s=1.0),
        build.request("V2", p, 1, 0.0, sim_time_s=1.0),
        build.request("V9", p, 1, 0.0, sim_time_s=5.0, emergency=True),
        build.request("V8", p, 1, 0.0, sim_time_s=0.5),
    ]
    expected = ["V9", "V8", "V2", "V3", "V1"]
    for permutation in itertools.permutations(requests):
        assert [r.vehicle_id for r in in_priority_order(permutation)] == expected
