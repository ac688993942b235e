"""`python -m mec_arbiter.replay < records.jsonl`: re-decide recorded requests and print JSON comparisons.

Input lines are AuditRecords (JSON), or objects {"record": AuditRecord, "replay": ReplayContext}. Replay
contexts are also looked up by record id in `--replay-log` (default: $ARBITER_STATE_DIR/<mec>-replay.jsonl
files), which the arbiter writes beside its audit stream until AuditRecord carries them (docs/arbitration.md).
One JSON object per record is printed: the recorded and the re-decided kind, approved plan and effective
step, whether they match, and whether the replay was exact (a replay context was available).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mindcavs_proto import AuditRecord, Decision

from .domain import ArbiterLimits, ArbitrationContext, Proposal, ReplayContext, RulesReasoner, redecide


def load_replay_contexts(paths: Iterable[Path]) -> dict[str, ReplayContext]:
    """Replay contexts by record id from replay-log files (later lines win)."""
    out: dict[str, ReplayContext] = {}
    for path in paths:
        if not path.is_file():
            continue
        with path.open(encoding="utf-8") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    ctx = ReplayContext.model_validate_json(line)
                except ValueError:
                    continue
                out[ctx.record_id] = ctx
    return out


class _RecordedLLM:
    """Replays an llm decision from its recorded output (falls back to rules exactly as the client did)."""

    def __init__(self, raw: str | None, name: str) -> None:
        self.raw = raw
        self.name = name

    def propose(self, request, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        from .llm import proposal_from_output

        if self.raw is not None and self.name == "llm":
            return proposal_from_output(self.raw, "llm")
        p = RulesReasoner().propose(request, context, limits)
        return Proposal(p.kind, p.plan, p.rationale, p.verdict, reasoner=self.name)


def compare(record: AuditRecord, replay: ReplayContext | None) -> dict[str, Any]:
    """Re-decide one record and compare the outcome with what was recorded."""
    reasoner = None
    if record.reasoner.startswith("llm"):
        reasoner = _RecordedLLM(replay.raw_output if replay else None, record.reasoner)
    decision: Decision = redecide(record, replay, reasoner)
    approved = decision.approved_plan.model_dump(mode="json") if decision.approved_plan else None
    recorded_plan = record.approved_plan.model_dump(mode="json") if record.approved_plan else None
    same = (
        decision.kind == record.kind and approved == recorded_plan and decision.effective_step == record.effective_step
    )
    return {
        "record_id": record.record_id,
        "request_id": record.request_id,
        "exact": replay is not None,
        "match": same,
        "recorded": {"kind": record.kind, "effective_step": record.effective_step, "approved_plan": recorded_plan},
        "replayed": {
            "kind": decision.kind,
            "effective_step": decision.effective_step,
            "approved_plan": approved,
            "rationale": decision.rationale,
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mec_arbiter.replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--replay-log", type=Path, action="append", default=[], help="replay-log file(s)")
    args = parser.parse_args(argv)
    logs = list(args.replay_log)
    state_dir = os.environ.get("ARBITER_STATE_DIR")
    if not logs and state_dir:
        logs = sorted(Path(state_dir).glob("*-replay.jsonl"))
    contexts = load_replay_contexts(logs)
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
            replay = replay or contexts.get(record.record_id)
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
