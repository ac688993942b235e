"""The arbiter journal's entries as types, and their JSON form (one object per line of `state.StateJournal`)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from mindcavs_proto import ActivePlan, DecisionKind, RunInfo

from .domain.active_plans import Rejection


class JournalError(ValueError):
    """A journal line that is JSON but no entry this arbiter knows."""


@dataclass(frozen=True)
class ChainEntry:
    """The audit chain's position, written before a batch's records are published (a seq is never reused)."""

    next_seq: int
    last_hash: str


@dataclass(frozen=True)
class StagedEntry:
    """An audit record sealed before its decision's reply left, in its stored form (`body`, sorted-key JSON).

    The batch's records reach the spool after its replies; a restart spools those no later `ChainEntry` covers.
    """

    seq: int
    record_hash: str
    body: str


@dataclass(frozen=True)
class DropEntry:
    """A vehicle left (its agent's liveliness token went away): its plan left D."""

    vehicle_id: str


@dataclass(frozen=True)
class DecisionEntry:
    """What one decision changed, written before its reply leaves the process."""

    kind: DecisionKind
    run_id: str
    draws: int | None  # latency draws of the run after it (None: the decision drew none)
    vehicle_id: str | None = None
    active: ActivePlan | None = None  # the plan it put into D ...
    end_step: int | None = None  # ... until this step
    rejection: Rejection | None = None  # or what D remembers of its NACK
    yields: tuple[PlanInD, ...] = ()  # yield plans of other vehicles it put into D (joint revision)


@dataclass(frozen=True)
class PlanInD:
    active: ActivePlan
    end_step: int


@dataclass(frozen=True)
class SnapshotEntry:
    """Everything needed to resume: chain, run, D (with end steps), rejections, counts, latency draws."""

    next_seq: int
    last_hash: str
    run: RunInfo | None = None
    plans: tuple[PlanInD, ...] = ()
    rejections: tuple[Rejection, ...] = ()
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    draws: int = 0
    last_step: int = 0


def to_line(entry: JournalEntry) -> str:
    """The entry's journal line: compact JSON; a staged record's stored form is embedded as it is (no re-encoding,
    no escaping), so it reads back byte for byte."""
    if isinstance(entry, StagedEntry):
        return f'{_staged_prefix(entry.seq, entry.record_hash)}{entry.body}}}\n'
    return json.dumps(to_json(entry), separators=(",", ":")) + "\n"


def from_line(line: str) -> JournalEntry:
    """The entry a journal line holds; json.JSONDecodeError if it is not JSON (a torn write), JournalError if it
    is no entry this arbiter knows."""
    if not line.startswith(_STAGED_OPENING):
        return from_json(json.loads(line))
    data = json.loads(line)
    try:
        prefix = _staged_prefix(int(data["seq"]), str(data["hash"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise JournalError(f"staged journal entry: {exc}") from exc
    body = line.rstrip("\n")[len(prefix):-1]
    if not line.startswith(prefix) or json.loads(body) != data["record"]:
        raise JournalError("staged journal entry: not in the form `to_line` writes")
    return StagedEntry(int(data["seq"]), str(data["hash"]), body)


_STAGED_OPENING = '{"op":"staged",'


def _staged_prefix(seq: int, record_hash: str) -> str:
    return f'{_STAGED_OPENING}"seq":{seq},"hash":{json.dumps(record_hash)},"record":'


JournalEntry = ChainEntry | StagedEntry | DropEntry | DecisionEntry | SnapshotEntry


def to_json(entry: JournalEntry) -> dict[str, Any]:
    """The entry as the journal stores it (an `op` names its type; a staged entry has only its line: `to_line`)."""
    match entry:
        case ChainEntry(next_seq, last_hash):
            return {"op": "chain", "next_seq": next_seq, "last_hash": last_hash}
        case DropEntry(vehicle_id):
            return {"op": "drop", "vehicle_id": vehicle_id}
        case DecisionEntry():
            out: dict[str, Any] = {"op": "decision", "kind": entry.kind, "run_id": entry.run_id, "draws": entry.draws}
            if entry.vehicle_id is not None:
                out["vehicle_id"] = entry.vehicle_id
            if entry.active is not None:
                out.update(active=entry.active.model_dump(mode="json"), end_step=entry.end_step)
            if entry.rejection is not None:
                out["rejection"] = asdict(entry.rejection)
            if entry.yields:
                out["yields"] = [
                    {"active": p.active.model_dump(mode="json"), "end_step": p.end_step} for p in entry.yields
                ]
            return out
        case SnapshotEntry():
            return {
                "op": "snapshot",
                "next_seq": entry.next_seq,
                "last_hash": entry.last_hash,
                "run": entry.run.model_dump(mode="json") if entry.run else None,
                "plans": [{"active": p.active.model_dump(mode="json"), "end_step": p.end_step} for p in entry.plans],
                "rejections": [asdict(r) for r in entry.rejections],
                "counts": entry.counts,
                "draws": entry.draws,
                "last_step": entry.last_step,
            }
    raise TypeError(f"not a journal entry: {entry!r}")


def from_json(data: dict[str, Any]) -> JournalEntry:
    """The entry a journal line holds; JournalError if its `op` is unknown or a field is missing or wrong."""
    op = data.get("op")
    try:
        if op == "chain":
            return ChainEntry(int(data["next_seq"]), str(data["last_hash"]))
        if op == "staged":  # the record's exact bytes are in the line: see `from_line`
            raise JournalError("a staged entry is read from its line, not from its parsed JSON")
        if op == "drop":
            return DropEntry(str(data["vehicle_id"]))
        if op == "decision":
            active = data.get("active")
            rejection = data.get("rejection")
            draws = data.get("draws")
            return DecisionEntry(
                kind=data["kind"],
                run_id=str(data["run_id"]),
                draws=int(draws) if draws is not None else None,
                vehicle_id=data.get("vehicle_id"),
                active=ActivePlan.model_validate(active) if active else None,
                end_step=int(data["end_step"]) if active else None,
                rejection=Rejection(**rejection) if rejection else None,
                yields=tuple(
                    PlanInD(ActivePlan.model_validate(p["active"]), int(p["end_step"])) for p in data.get("yields", [])
                ),
            )
        if op == "snapshot":
            run = data.get("run")
            return SnapshotEntry(
                next_seq=int(data["next_seq"]),
                last_hash=str(data["last_hash"]),
                run=RunInfo.model_validate(run) if run else None,
                plans=tuple(
                    PlanInD(ActivePlan.model_validate(p["active"]), int(p["end_step"])) for p in data.get("plans", [])
                ),
                rejections=tuple(Rejection(**r) for r in data.get("rejections", [])),
                counts={rid: {k: int(n) for k, n in c.items()} for rid, c in data.get("counts", {}).items()},
                draws=int(data.get("draws", 0)),
                last_step=int(data.get("last_step", 0)),
            )
    except (KeyError, TypeError, ValueError) as exc:
        raise JournalError(f"journal entry {op!r}: {exc}") from exc
    raise JournalError(f"unknown journal entry op {op!r}")
