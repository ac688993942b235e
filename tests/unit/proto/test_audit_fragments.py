"""Sealing with shared canonical fragments gives the very bytes (and hash) of plain canonical encoding."""

from __future__ import annotations

import json
import math

import pytest
from mindcavs_proto import (
    BSM,
    GENESIS_HASH,
    ActivePlan,
    AuditRecord,
    CanonicalFragments,
    Intent,
    Observation,
    Plan,
    PlanPrimitive,
    ReplayContext,
    RoadSpec,
    SceneGrid,
    ValidatorVerdict,
    canonical_bytes,
    compute_hash,
    seal,
    seal_encoded,
)


def _plan(lane: int, speed_mps: float) -> Plan:
    return Plan(primitives=(PlanPrimitive(target_lane=lane, speed_mps=speed_mps, hold_s=2.5),))


def _bsm(i: int, step: int) -> BSM:
    return BSM(
        vehicle_id=f"V{i}",
        step=step,
        sim_time_s=round(step * 0.1, 9),
        x_m=20.0 + 7.3 * i + 1.1 * step,
        y_m=0.0,
        speed_mps=11.1 + i / 3,
        heading_rad=0.0,
        lane=1 + i % 3,
    )


def _active(i: int) -> ActivePlan:
    return ActivePlan(
        vehicle_id=f"V{i}",
        request_id=f"r:V{i}:0",
        plan=_plan(1 + i % 3, 10.0 + i / 7),
        start_step=i,
        start_sim_time_s=i / 10,
        start_x_m=20.0 + 7.3 * i,
        start_lane=1 + i % 3,
        start_speed_mps=10.0 + i / 7,
    )


def _record(seq: int, context: tuple[ActivePlan, ...], bsms: tuple[BSM, ...] | None, rationale: str) -> AuditRecord:
    plan = _plan(2, 12.0)
    observation = Observation(
        vehicle_id="V0",
        step=3,
        sim_time_s=0.3,
        x_m=60.0,
        y_m=0.0,
        heading_rad=0.0,
        speed_mps=11.1,
        lane=1,
        scene=SceneGrid(cell_length_m=5.0, behind_m=10.0, ahead_m=10.0, rows=("..E.", "x...")),
    )
    replay = None
    if bsms is not None:
        replay = ReplayContext(
            request_step=3,
            request_sim_time_s=0.3,
            decided_step=4,
            bsms=bsms,
            road=RoadSpec(lanes_count=3),
            dt_s=0.1,
            mode="mind",
            seed=seq,
            limits={"d_safe_m": 5.0, "max_candidates": 32},
            latency={"ack_s": 0.1},
            jitter_s=1e-05,
            reasoner="rules",
            raw_output=None if seq % 2 else '{"kind": "ACK"}',
        )
    return AuditRecord(
        record_id=f"mec:{seq}",
        mec_id="mec",
        seq=seq,
        run_id="r",
        request_id=f"r:V0:{seq}",
        vehicle_id="V0",
        kind="NACK",
        step=4,
        sim_time_s=0.4,
        effective_step=7,
        wall_time_unix_s=1.7e9 + seq / 3,
        arbitration_latency_ms=0.123456789,
        reasoner="rules",
        config_version="v1",
        intent=Intent(goal="keep lane", maneuver="keep_lane", horizon_s=2.5),
        plan=plan,
        approved_plan=None,
        observation=observation,
        rationale=rationale,
        verdict=ValidatorVerdict(ok=False, conflicts_with=("V1",)),
        context=context,
        replay=replay,
        prev_hash=GENESIS_HASH,
    )


@pytest.mark.parametrize("max_items", [1, 3, 8192])
def test_fragments_give_the_plain_canonical_bytes(max_items):
    fragments = CanonicalFragments(max_items=max_items)
    plans = [_active(i) for i in range(6)]
    bsms = [_bsm(i, 4) for i in range(6)]
    cases = [
        _record(0, tuple(plans), tuple(bsms), "conflict with V1 — gap 3.2 m < 5 m"),  # non-ASCII kept as is
        _record(1, tuple(plans[1:4]), tuple(bsms[:2]), "same objects again, fewer of them"),
        _record(2, (), None, "no context and no replay"),
        _record(3, (plans[0],), (), "empty BSM list"),
        _record(4, tuple(plans), tuple(bsms), "every fragment reused"),
    ]
    for record in cases:
        assert canonical_bytes(record, fragments) == canonical_bytes(record)
        sealed, body = seal_encoded(record, fragments)
        assert sealed.hash == compute_hash(record) and sealed == seal(record)
        # the stored form: every field, hash included, sorted-key compact JSON (as cloud-audit's body column)
        plain = json.dumps(sealed.model_dump(mode="json"), sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        assert body == plain.encode("utf-8")


def test_a_changed_object_is_encoded_anew_not_served_from_the_cache():
    fragments = CanonicalFragments()
    first = _bsm(1, 4)
    assert canonical_bytes(_record(0, (), (first,), "x"), fragments) == canonical_bytes(_record(0, (), (first,), "x"))
    moved = first.model_copy(update={"x_m": first.x_m + 1.0})  # another object (its id may even be reused)
    del first
    record = _record(0, (), (moved,), "x")
    assert canonical_bytes(record, fragments) == canonical_bytes(record)


def test_non_finite_values_encode_as_plain_json_does():
    fragments = CanonicalFragments()
    odd = _bsm(2, 4).model_copy(update={"speed_mps": math.inf})
    record = _record(5, (_active(2),), (odd,), "inf speed")
    assert canonical_bytes(record, fragments) == canonical_bytes(record)
