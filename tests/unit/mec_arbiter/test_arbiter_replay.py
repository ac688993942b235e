"""Replay: `redecide(record)` reproduces each decision exactly from the AuditRecord alone; the CLI compares."""

from __future__ import annotations

import io
import json

import pytest
from mec_arbiter.domain import ArbiterLimits, RulesReasoner, redecide
from mec_arbiter.replay import main as replay_main
from mec_arbiter.replay import redecide_record
from mec_arbiter.service import ArbiterService
from mindcavs_proto import AuditRecord, RunInfo, compute_hash, load_scenario

V = 11.1111


def _decided(build, mode="mind", max_candidates=32):
    """A few decisions of different kinds with their sealed records (which carry the replay context)."""
    spec = load_scenario("S1")
    run = RunInfo(run_id="r1", scenario=spec, mode=mode, seed=5)
    bsms = (build.bsm("V1", 1, 56.0, step=1), build.bsm("V2", 2, 50.0, step=1), build.bsm("V3", 4, 200.0, step=1))
    arb = ArbiterService("mec-1", RulesReasoner(max_candidates=max_candidates), ArbiterLimits(), config_version="test")
    arb.start_run(run)
    arb.on_tick(build.tick(0, (), run=run))
    arb.on_tick(build.tick(1, bsms))
    batch = [
        build.request("V1", build.plan((2, V, 2.5), (3, V, 2.5), (4, V, 2.5), (4, V, 2.0)), 1, 56.0),
        build.request("V2", build.plan((3, V, 2.5), (3, V, 2.0)), 2, 50.0),
        build.request("V3", build.plan((6, V, 2.5)), 4, 200.0),
    ]
    out = []
    for outcome in arb.decide_iter(batch, decided_step=1):
        out.append((outcome.decision, arb.seal(outcome)))
    late = build.request("V3", build.plan((4, V, 2.0)), 4, 200.0, step=1, request_id="V3-late")
    outcome = arb.reject_outcome(late, "arrived after its batch was decided at step 1", decided_step=2)
    out.append((outcome.decision, arb.seal(outcome)))
    return out


def _same(a, b) -> None:
    assert (a.kind, a.approved_plan, a.effective_step, a.verdict) == (
        b.kind,
        b.approved_plan,
        b.effective_step,
        b.verdict,
    )
    assert a.model_dump() == b.model_dump()


@pytest.mark.parametrize("mode", ["mind", "fcfs"])
def test_redecide_reproduces_every_decision_from_the_record_alone(build, mode):
    decided = _decided(build, mode)
    assert {d.kind for d, _ in decided} >= {"NACK"}
    if mode == "mind":
        assert {d.kind for d, _ in decided} == {"ACK", "PLAN", "NACK"}
    for decision, record in decided:
        assert record.replay is not None and record.hash == compute_hash(record)  # the context is hashed too
        wire = AuditRecord.model_validate_json(record.model_dump_json())  # as the cloud stores and sends it
        _same(redecide(wire), decision)


def test_the_search_bound_is_part_of_the_replay_context(build):
    (_, first), *_ = _decided(build, max_candidates=3)
    assert first.replay.limits["max_candidates"] == 3
    decided = _decided(build, max_candidates=3)
    for decision, record in decided:
        _same(redecide(record), decision)


def test_a_decision_the_node_made_itself_replays_as_that_nack(build):
    *_, (decision, record) = _decided(build)
    assert record.reasoner == "arbiter" and record.replay.reasoner == "arbiter"
    _same(redecide(record), decision)


def test_redecide_without_a_replay_context_is_only_approximate(build):
    (decision, record), *_ = _decided(build)
    approx = redecide(record.model_copy(update={"replay": None}))  # no BSMs of the others: V2's presence is unknown
    assert approx.request_id == decision.request_id  # it runs; it may decide differently


def test_recorded_llm_output_is_replayed_not_asked(build):
    (decision, record), *_ = _decided(build)
    raw = json.dumps({"kind": "NACK", "plan": None, "rationale": "busy road"})
    replay = record.replay.model_copy(update={"reasoner": "llm", "raw_output": raw})
    again = redecide_record(record.model_copy(update={"reasoner": "llm", "replay": replay}))
    assert again.kind == "NACK" and again.rationale == "llm: busy road" and again.reasoner == "llm"


def test_replay_cli_prints_a_matching_comparison_per_record(build, monkeypatch, capsys):
    decided = _decided(build)
    monkeypatch.setattr("sys.stdin", io.StringIO("".join(r.model_dump_json() + "\n" for _, r in decided)))
    assert replay_main([]) == 0
    results = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["match"] for r in results] == [True] * len(decided)
    assert all(r["exact"] for r in results)
    assert [r["recorded"]["kind"] for r in results] == [d.kind for d, _ in decided]


def test_replay_cli_reads_old_replay_logs_for_records_without_a_context(build, monkeypatch, capsys, tmp_path):
    decided = _decided(build)
    log = tmp_path / "mec-1-replay.jsonl"
    lines = [
        json.dumps({"record_id": r.record_id, "record_hash": r.hash, **r.replay.model_dump(mode="json")})
        for _, r in decided
    ]
    log.write_text("\n".join(lines) + "\n")
    bare = [r.model_copy(update={"replay": None}).model_dump_json() for _, r in decided]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(bare) + "\nnot json\n"))
    assert replay_main(["--replay-log", str(log)]) == 1  # the garbage line is reported, the rest still matches
    results = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r.get("match") for r in results[:-1]] == [True] * len(decided)
    assert all(r["exact"] for r in results[:-1])
    assert "error" in results[-1]


def test_records_without_the_side_follow_limit_are_re_decided_without_it():
    from mec_arbiter.domain.replay import limits_dict, limits_from

    assert limits_from(limits_dict(ArbiterLimits(), None)).side_follow is True
    assert limits_from(limits_dict(ArbiterLimits(side_follow=False), None)).side_follow is False
    older = {k: v for k, v in limits_dict(ArbiterLimits(), None).items() if not k.startswith("side_follow")}
    assert limits_from(older).side_follow is False  # decided before the rule existed
