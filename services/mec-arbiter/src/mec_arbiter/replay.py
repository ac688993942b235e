"""Replay of recorded decisions: `redecide_record` (the node's replay queryable and this CLI use it) and the CLI.

`python -m mec_arbiter.replay < records.jsonl` re-decides AuditRecords (one JSON object per line, or objects
{"record": AuditRecord, "replay": ReplayContext}) and prints one JSON comparison per record: the recorded and
the re-decided kind, approved plan and effective step, whether they match, and whether the replay was exact
(a replay context was available: `record.replay`, which the arbiter fills for every decision). Records written
before records carried it can be paired with the old `<mec>-replay.jsonl` files via `--replay-log`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mindcavs_proto import AuditRecord, Decision, ReplayContext

from .domain import ArbiterLimits, ArbitrationContext, Proposal, Reasoner, redecide
from .domain.replay import default_reasoner

_LEGACY_KEYS = ("record_id", "record_hash")  # the old local replay log keyed contexts by record


def load_replay_contexts(paths: Iterable[Path]) -> dict[str, ReplayContext]:
    """Replay contexts by record id from old replay-log files (later lines win); unreadable lines are skipped."""
    out: dict[str, ReplayContext] = {}
    for path in paths:
        if not path.is_file():
            continue
        with path.open(encoding="utf-8") as f:
            for line in f:
                try:
                    data = json.loads(line)
                    record_id = data.pop("record_id")
                    for key in _LEGACY_KEYS:
                        data.pop(key, None)
                    out[str(record_id)] = ReplayContext.model_validate(data)
                except (ValueError, KeyError, TypeError, AttributeError):
                    continue
    return out


class _RecordedLLM:
    """Replays an llm decision from its recorded output (falls back to rules exactly as the client did)."""

    def __init__(self, raw: str | None, name: str, fallback: Reasoner) -> None:
        self.raw = raw
        self.name = name
        self.fallback = fallback

    def propose(self, request, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        from .llm import proposal_from_output

        if self.raw is not None and self.name == "llm":
            return proposal_from_output(self.raw, "llm")
        p = self.fallback.propose(request, context, limits)
        return Proposal(p.kind, p.plan, p.rationale, p.verdict, reasoner=self.name)


def redecide_record(record: AuditRecord, replay: ReplayContext | None = None) -> Decision:
    """Re-decide one record with the reasoner it was decided by (an LLM's recorded answer is replayed, not asked)."""
    replay = replay if replay is not None else record.replay
    reasoner = None
    if record.reasoner.startswith("llm"):
        reasoner = _RecordedLLM(replay.raw_output if replay else None, record.reasoner, default_reasoner(replay))
    return redecide(record, replay, reasoner)


def compare(record: AuditRecord, replay: ReplayContext | None = None) -> dict[str, Any]:
    """Re-decide one record and compare kind, approved plan, effective step and verdict with what was recorded."""
    replay = replay if replay is not None else record.replay
    decision: Decision = redecide_record(record, replay)
    recorded, replayed = _compared(record), _compared(decision)
    return {
        "record_id": record.record_id,
        "request_id": record.request_id,
        "exact": replay is not None,
        "match": recorded == replayed,
        "recorded": recorded,
        "replayed": {**replayed, "rationale": decision.rationale},
    }


def _compared(decision: Any) -> dict[str, Any]:
    # conflicts are a set of vehicle ids: their order carries no meaning
    plan = decision.approved_plan
    return {
        "kind": decision.kind,
        "effective_step": decision.effective_step,
        "approved_plan": plan.model_dump(mode="json") if plan is not None else None,
        "verdict_ok": decision.verdict.ok,
        "conflicts_with": sorted(decision.verdict.conflicts_with),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mec_arbiter.replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--replay-log", type=Path, action="append", default=[], help="old replay-log file(s) for records without one"
    )
    args = parser.parse_args(argv)
    contexts = load_replay_contexts(args.replay_log)
    status = 0
    for number, line in enumerate(sys.stdin, start=1):
        line = line.strip()
        if not line:
            continue
        try:
            data = json.loads(line)
            if "record" in data:
                record = AuditRecord.model_validate(data["record"])
                replay = ReplayContext.model_validate(data["replay"]) if data.get("replay") else None
            else:
                record = AuditRecord.model_validate(data)
                replay = None
            replay = replay or record.replay or contexts.get(record.record_id)
            result = compare(record, replay)
        except Exception as exc:  # one bad line must not stop the others
            result = {"line": number, "error": f"{type(exc).__name__}: {exc}"}
            status = 1
        else:
            if not result["match"]:
                status = 1
        sys.stdout.write(json.dumps(result, separators=(",", ":")) + "\n")
    return status


if __name__ == "__main__":
    sys.exit(main())
