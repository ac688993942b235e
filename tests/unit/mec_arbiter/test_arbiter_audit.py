"""Arbiter core: audit records form a gap-free, hash-linked chain per MEC with the context D before each decision."""

from __future__ import annotations

from mindcavs_proto import GENESIS_HASH, AuditRecord, compute_hash
from mindcavs_proto.codec import decode, encode

V = 11.1111


def test_records_are_sequenced_and_hash_chained(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 108.0), build.bsm("V3", 4, 300.0)))
    batch = [
        build.request("V1", build.plan((2, V, 6.0)), 1, 100.0),
        build.request("V2", build.plan((2, V, 6.0)), 3, 108.0),
        build.request("V3", build.plan((4, V, 6.0)), 4, 300.0),
    ]
    records = [r for _, r in arb.decide_batch(batch, decided_step=1)]
    assert [r.seq for r in records] == [0, 1, 2]
    assert [r.record_id for r in records] == ["mec-1:0", "mec-1:1", "mec-1:2"]
    assert records[0].prev_hash == GENESIS_HASH
    assert [r.prev_hash for r in records[1:]] == [r.hash for r in records[:-1]]
    for record in records:
        assert record.hash == compute_hash(record) and len(record.hash) == 64
        assert decode(AuditRecord, encode(record)) == record  # survives the wire unchanged
    assert [r.kind for r in records] == ["ACK", "PLAN", "ACK"]


def test_record_carries_the_request_the_outcome_and_d_before_the_decision(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 300.0)))
    v1 = build.request("V1", build.plan((2, V, 6.0)), 1, 100.0)
    v2 = build.request("V2", build.plan((3, V, 6.0)), 3, 300.0)
    (d1, r1), (d2, r2) = arb.decide_batch([v1, v2], decided_step=1)
    assert r1.context == ()  # D was empty before V1's decision
    assert [p.vehicle_id for p in r2.context] == ["V1"]  # ... and held V1's plan before V2's
    assert r1.intent == v1.intent and r1.plan == v1.plan and r1.observation == v1.observation
    assert r1.approved_plan == v1.plan and r1.rationale == d1.rationale and r1.verdict == d1.verdict
    assert (r1.step, r1.effective_step, r1.kind) == (1, d1.effective_step, "ACK")
    assert r1.reasoner == "rules" and r1.config_version == "test-config" and r1.mec_id == "mec-1"
    assert r1.arbitration_latency_ms > 0 and r1.wall_time_unix_s > 1.6e9


def test_chain_continues_across_runs_for_the_process_lifetime(build):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    ((_, first),) = arb.decide_batch([build.request("V1", build.plan((1, V, 4.0)), 1, 100.0)], decided_step=1)
    run2 = build.run_info("r2", seed=7)
    arb.start_run(run2)
    arb.on_tick(build.tick(0, (build.bsm("V1", 1, 100.0),), run=run2, run_id="r2"))
    req = build.request("V1", build.plan((1, V, 4.0)), 1, 100.0, run_id="r2")
    ((_, second),) = arb.decide_batch([req], decided_step=1)
    assert (second.seq, second.record_id, second.run_id) == (1, "mec-1:1", "r2")
    assert second.prev_hash == first.hash
