"""Replay: `redecide(record, replay_context)` reproduces each decision exactly; the CLI prints comparisons."""

from __future__ import annotations

import io
import json

import pytest
from mec_arbiter.domain import redecide
from mec_arbiter.replay import main as replay_main
from mindcavs_proto import RunInfo, load_scenario

V = 11.1111


def _decided(build, mode="mind"):
    """A few decisions of different kinds, with their records and replay contexts."""
    spec = load_scenario("S1")
    run = RunInfo(run_id="r1", scenario=spec, mode=mode, seed=5)
    bsms = (build.bsm("V1", 1, 56.0, step=1), build.bsm("V2", 2, 50.0, step=1), build.bsm("V3", 4, 200.0, step=1))
    arb = build.arbiter(run=run)
    arb.on_tick(build.tick(1, bsms))
    batch = [
        build.request("V1", build.plan((2, V, 2.5), (3, V, 2.5), (4, V, 2.5), (4, V, 2.0)), 1, 56.0),
        build.request("V2", build.plan((3, V, 2.5), (3, V, 2.0)), 2, 50.0),
        build.request("V3", build.plan((6, V, 2.5)), 4, 200.0),
    ]
    out = []
    for outcome in arb.decide_iter(batch, decided_step=1):
        record = arb.seal(outcome)
        out.append((outcome.decision, record, outcome.replay))
    return out


@pytest.mark.parametrize("mode", ["mind", "fcfs"])
def test_redecide_reproduces_every_decision(build, mode):
    decided = _decided(build, mode)
    assert {d.kind for d, _, _ in decided} >= {"NACK"}
    for decision, record, replay in decided:
        assert replay is not None and replay.record_id == record.record_id and replay.record_hash == record.hash
        again = redecide(record, replay)
        assert again.model_dump() == decision.model_dump()


def test_redecide_without_the_replay_context_is_only_approximate(build):
    (decision, record, _), *_ = _decided(build)
    approx = redecide(record)  # no BSMs of the others: V2's presence is unknown
    assert approx.request_id == decision.request_id  # it runs; it may decide differently


def test_replay_cli_prints_a_matching_comparison_per_record(build, monkeypatch, capsys):
    decided = _decided(build)
    lines = [
        json.dumps({"record": r.model_dump(mode="json"), "replay": c.model_dump(mode="json")}) for _, r, c in decided
    ]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
    assert replay_main([]) == 0
    results = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["match"] for r in results] == [True] * len(decided)
    assert all(r["exact"] for r in results)
    assert [r["recorded"]["kind"] for r in results] == [d.kind for d, _, _ in decided]


def test_replay_cli_reads_contexts_from_a_replay_log(build, monkeypatch, capsys, tmp_path):
    decided = _decided(build)
    log = tmp_path / "mec-1-replay.jsonl"
    log.write_text("\n".join(c.model_dump_json() for _, _, c in decided) + "\n")
    monkeypatch.setattr(
        "sys.stdin", io.StringIO("\n".join(r.model_dump_json() for _, r, _ in decided) + "\nnot json\n")
    )
    assert replay_main(["--replay-log", str(log)]) == 1  # the garbage line is reported, the rest still matches
    results = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r.get("match") for r in results[:-1]] == [True] * len(decided)
    assert "error" in results[-1]
