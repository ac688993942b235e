"""Reasoner interface (the paper's arbitration agent) and the deterministic rules reasoner."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from mindcavs_proto import DecisionKind, IntentRequest, Plan, ValidatorVerdict

from .context import ArbiterLimits, ArbitrationContext
from .validator import validate


@dataclass(frozen=True)
class Proposal:
    """A reasoner's answer before the safety validator: ACK (plan as is), PLAN (revised) or NACK."""

    kind: DecisionKind
    plan: Plan | None
    rationale: str
    verdict: ValidatorVerdict | None = None  # the validator verdict the reasoner based this on, if any


class Reasoner(Protocol):
    """Proposes a decision for one request; its output is always re-validated by the arbiter.

    Implementations must be deterministic given their inputs (and any seed they were built with),
    so that runs replay exactly.
    """

    name: str

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal: ...


class RulesReasoner:
    """ACK when the validator passes, NACK with the validator's reasons otherwise (no revision yet)."""

    name = "rules"

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        verdict = validate(request, context, limits)
        if verdict.ok:
            others = ({p.vehicle_id for p in context.active_plans} | set(context.bsms)) - {request.vehicle_id}
            return Proposal(
                kind="ACK",
                plan=request.plan,
                rationale=f"approved as proposed: well-formed and conflict-free against {len(others)} other vehicle(s)",
                verdict=verdict,
            )
        return Proposal(kind="NACK", plan=None, rationale="rejected: " + "; ".join(verdict.reasons), verdict=verdict)


REASONERS: dict[str, type] = {"rules": RulesReasoner}


def make_reasoner(name: str) -> Reasoner:
    """Build a reasoner by name; ValueError naming the known ones otherwise."""
    try:
        return REASONERS[name]()
    except KeyError:
        raise ValueError(f"unknown reasoner {name!r}; known: {', '.join(sorted(REASONERS))}") from None
