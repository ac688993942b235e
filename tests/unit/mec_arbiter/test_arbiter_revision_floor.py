"""A revision never has the requester hold less than half its speed to open or meet a gap (no crawl)."""

from __future__ import annotations

from mec_arbiter.domain import ArbiterLimits, start_state
from mec_arbiter.domain.gaps import AlignBounds, gap_alignments
from mec_arbiter.domain.replay import limits_from
from mec_arbiter.domain.revision import generate
from mec_arbiter.domain.validator import build_traffic, rules_of

V = 11.1111
SLOW_MPS = 6.0  # in a slow lane a -4 m/s gap-opening phase would be a third of its speed


def _held_speeds(candidates) -> list[float]:
    """The speed each candidate holds in the current lane before its first change (what the arbiter chose)."""
    return [c.primitives[0].speed_mps for c in candidates]


def test_no_gap_opening_speed_below_half_the_start_speed(build):
    req = build.request("V1", build.plan((2, SLOW_MPS, 2.5), (2, SLOW_MPS, 2.0)), lane=1, x_m=100.0,
                        speed_mps=SLOW_MPS)
    ctx = build.context(bsms=(build.bsm("V1", 1, 100.0, SLOW_MPS),), effective_step=2)
    start = start_state(req, ctx)
    floor = ArbiterLimits().revision_floor_mps(start.speed_mps)
    assert abs(floor - SLOW_MPS / 2) < 0.2
    unfloored = [c for c in generate(req, start, ctx) if c.family.startswith("speed")]
    assert min(_held_speeds(unfloored)) < floor  # the -4 m/s family, as before
    floored = [c for c in generate(req, start, ctx, floor) if c.family.startswith("speed")]
    assert floored and min(_held_speeds(floored)) >= floor
    assert {c.family for c in unfloored} - {c.family for c in floored} == {f"speed {SLOW_MPS - 4.0:.2f}"}


def test_no_gap_alignment_below_the_floor(build):
    # V1 level with P1 in lane 2 and a gap only well behind it: the shortest holds reach it by slowing hard
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("P0", 2, 60.0), build.bsm("P1", 2, 101.0), build.bsm("P2", 2, 123.0))
    limits = ArbiterLimits()
    traffic = build_traffic(build.context(bsms=bsms), limits, "V1", 0, 80)
    rules, dynamics = rules_of(limits), limits.dynamics(4.0)
    unfloored = gap_alignments(traffic, 2, AlignBounds(100.0, V, 13.8889, 3.0, 6.0, 0.1), rules, dynamics)
    floor = limits.revision_floor_mps(V)
    assert any(a.speed_mps < floor for a in unfloored)
    floored = gap_alignments(traffic, 2, AlignBounds(100.0, V, 13.8889, 3.0, 6.0, 0.1, floor), rules, dynamics)
    assert floored and all(a.speed_mps >= floor - 1e-6 for a in floored)


def test_records_decided_before_the_floor_are_re_decided_without_it():
    assert limits_from({}).revision_floor_share == 0.0
    assert limits_from({"revision_floor_share": 0.5}).revision_floor_share == 0.5
    assert ArbiterLimits(revision_floor_share=0.0).revision_floor_mps(V) == 0.0
