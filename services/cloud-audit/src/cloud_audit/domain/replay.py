"""Comparison of a recorded decision with the arbiter's re-decision of the same request, field by field (pure)."""

from __future__ import annotations

from typing import Any

from mindcavs_proto import AuditRecord

from ..models import FieldDifference

COMPARED_FIELDS = ("kind", "approved_plan", "effective_step", "verdict.ok", "verdict.conflicts_with")


def _fields(kind: str, approved_plan: Any, effective_step: int, ok: bool, conflicts: tuple[str, ...]) -> dict[str, Any]:
    plan = approved_plan.model_dump(mode="json") if approved_plan is not None else None
    # Conflicts are a set of vehicle ids: their order carries no meaning.
    return dict(zip(COMPARED_FIELDS, (kind, plan, effective_step, ok, sorted(conflicts)), strict=True))


def compare(record: AuditRecord, decision: Any) -> list[FieldDifference]:
    """The compared fields in which `decision` (a proto Decision) differs from the recorded one; [] when equal."""
    recorded = _fields(
        record.kind, record.approved_plan, record.effective_step, record.verdict.ok, record.verdict.conflicts_with
    )
    replayed = _fields(
        decision.kind,
        decision.approved_plan,
        decision.effective_step,
        decision.verdict.ok,
        decision.verdict.conflicts_with,
    )
    return [
        FieldDifference(field=name, recorded=recorded[name], replayed=replayed[name])
        for name in COMPARED_FIELDS
        if recorded[name] != replayed[name]
    ]
