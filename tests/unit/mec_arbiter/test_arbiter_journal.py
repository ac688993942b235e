"""Durable state: the journal rebuilds D, counts, the audit chain and the latency stream of an arbiter."""

from __future__ import annotations

from mec_arbiter.domain import ArbiterLimits, Rejection, RulesReasoner
from mec_arbiter.journal import ChainEntry, DecisionEntry, DropEntry, StagedEntry, from_json, to_json, to_line
from mec_arbiter.service import ArbiterService
from mec_arbiter.state import StateJournal
from mindcavs_proto import AuditRecord, decode

V = 11.1111


def _fresh():
    return ArbiterService("mec-1", RulesReasoner(), ArbiterLimits(), config_version="test-config")


def _run_steps(build, arb, journal, steps):
    bsms = (build.bsm("V1", 1, 100.0), build.bsm("V2", 3, 160.0))
    for k in steps:
        arb.on_tick(build.tick(k, bsms))
        req = build.request(
            "V1" if k % 2 else "V2",
            build.plan((2, V, 2.5), (2, V, 2.0)),
            1 if k % 2 else 3,
            100.0 if k % 2 else 160.0,
            step=k - 1,
            request_id=f"r{k}",
        )
        outcomes = list(arb.decide_iter([req], decided_step=k))
        for o in outcomes:
            journal.append(o.entry)
        records = [arb.seal(o) for o in outcomes]
        journal.append(arb.chain_entry())
        yield from zip(outcomes, records, strict=True)


def test_a_restarted_arbiter_continues_exactly_where_the_journal_left_it(build, tmp_path):
    run = build.run_info(seed=4)
    original = build.arbiter(run=run)
    journal = StateJournal(tmp_path, "mec-1")
    journal.rewrite(original.snapshot_entry())
    list(_run_steps(build, original, journal, range(1, 4)))
    journal.close()

    restarted = _fresh()
    for entry in StateJournal(tmp_path, "mec-1").load():
        restarted.apply(entry)
    assert restarted.run == original.run
    assert restarted.db.snapshot() == original.db.snapshot()
    assert [restarted.db.end_step(p.vehicle_id) for p in restarted.db.snapshot()] == [
        original.db.end_step(p.vehicle_id) for p in original.db.snapshot()
    ]
    assert (restarted.next_seq, restarted.last_hash) == (original.next_seq, original.last_hash)
    assert restarted.status() == original.status()
    # the next decision is the same for both (same D, same position in the seeded latency stream)
    ((a_outcome, a_record),) = list(_run_steps(build, original, StateJournal(tmp_path / "a", "m"), [4]))
    ((b_outcome, b_record),) = list(_run_steps(build, restarted, StateJournal(tmp_path / "b", "m"), [4]))
    assert a_outcome.decision == b_outcome.decision
    assert a_record.prev_hash == b_record.prev_hash and a_record.seq == b_record.seq


def test_a_torn_last_line_is_ignored(build, tmp_path):
    journal = StateJournal(tmp_path, "mec-1")
    arb = build.arbiter()
    journal.rewrite(arb.snapshot_entry())
    journal.append(ChainEntry(7, "a" * 64))
    journal.close()
    with journal.path.open("a") as f:
        f.write('{"op": "chain", "next_se')
    entries = StateJournal(tmp_path, "mec-1").load()
    restarted = _fresh()
    for entry in entries:
        restarted.apply(entry)
    assert restarted.next_seq == 7 and restarted.run == arb.run


def test_every_entry_reads_back_as_it_was_written_and_an_unknown_op_is_skipped(build, tmp_path):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    (outcome,) = arb.decide_iter([build.request("V1", build.plan((1, V, 2.0)), 1, 100.0)], decided_step=1)
    entries = [arb.snapshot_entry(), outcome.entry, arb.chain_entry(), DropEntry("V1")]
    assert outcome.entry.active is not None  # an approval: the entry carries the plan put into D
    journal = StateJournal(tmp_path, "mec-1")
    for entry in entries:
        journal.append(entry)
    journal.close()
    with journal.path.open("a") as f:
        f.write('{"op": "step", "step": 3}\n')  # no arbiter writes this: it is ignored, not applied
    assert StateJournal(tmp_path, "mec-1").load() == entries


def test_a_decision_line_of_the_earlier_untyped_journal_still_loads():
    line = {"op": "decision", "kind": "NACK", "run_id": "r1", "draws": 3, "vehicle_id": "V1",
            "rejection": {"vehicle_id": "V1", "request_id": "V1-0", "step": 0, "sim_time_s": 0.0, "reason": "no"}}
    entry = from_json(line)
    assert entry == DecisionEntry(kind="NACK", run_id="r1", draws=3, vehicle_id="V1",
                                  rejection=Rejection("V1", "V1-0", 0, 0.0, "no"))
    assert to_json(entry) == line


def _staged(arb, build):
    """One decision's journal entry and its sealed record as a staged entry, as the node writes them."""
    (outcome,) = arb.decide_iter([build.request("V1", build.plan((1, V, 2.0)), 1, 100.0)], decided_step=1)
    ((record, body),) = arb.seal_all(outcome)
    return outcome, record, StagedEntry(record.seq, record.hash, body.decode())


def test_a_staged_record_reads_back_byte_for_byte_and_is_unspooled_until_a_chain_entry_covers_it(build, tmp_path):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    journal = StateJournal(tmp_path, "mec-1")
    journal.rewrite(arb.snapshot_entry())
    outcome, record, staged = _staged(arb, build)
    journal.append(outcome.entry)
    journal.append(staged)
    journal.close()
    loaded = StateJournal(tmp_path, "mec-1").load()
    assert loaded[-1] == staged  # the exact stored bytes, so the hash and any signature over it still hold
    assert decode(AuditRecord, loaded[-1].body.encode()).hash == record.hash

    restarted = _fresh()
    for entry in loaded:
        restarted.apply(entry)
    assert (restarted.next_seq, restarted.last_hash) == (record.seq + 1, record.hash)  # resumes after it
    assert restarted.take_unspooled() == [staged]
    assert restarted.take_unspooled() == []

    # once the batch is spooled its chain entry follows: a restart has nothing left to spool
    with_chain = _fresh()
    for entry in [*loaded, arb.chain_entry()]:
        with_chain.apply(entry)
    assert with_chain.take_unspooled() == []


def test_a_torn_staged_line_is_ignored(build, tmp_path):
    arb = build.arbiter(bsms=(build.bsm("V1", 1, 100.0),))
    journal = StateJournal(tmp_path, "mec-1")
    journal.rewrite(arb.snapshot_entry())
    _, _, staged = _staged(arb, build)
    journal.close()
    with journal.path.open("a") as f:
        f.write(to_line(staged)[:-40])  # the process died mid-write
    restarted = _fresh()
    for entry in StateJournal(tmp_path, "mec-1").load():
        restarted.apply(entry)
    assert restarted.take_unspooled() == [] and restarted.next_seq == 0
