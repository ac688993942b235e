"""Reasoner interface (the paper's arbitration agent) and the deterministic rules reasoner with plan revision."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from mindcavs_proto import DecisionKind, IntentRequest, Plan, ValidatorVerdict

from .context import ArbiterLimits, ArbitrationContext
from .revision import MAX_CANDIDATES, UtilityWeights, finalize, revise
from .validator import check


@dataclass(frozen=True)
class Proposal:
    """A reasoner's answer before the safety validator: ACK (plan as is), PLAN (revised) or NACK."""

    kind: DecisionKind
    plan: Plan | None
    rationale: str
    verdict: ValidatorVerdict | None = None  # the validator verdict the reasoner based this on, if any
    reasoner: str | None = None  # who actually decided, when not the reasoner's own name (e.g. a fallback)
    raw_output: str | None = None  # what an LLM answered, verbatim (kept for replay)
    # The deterministic validator's verdict on exactly `plan` at the step it would take effect, when the
    # reasoner already ran it (only trusted for reasoners that declare `validates_itself`).
    final_verdict: ValidatorVerdict | None = None


class Reasoner(Protocol):
    """Proposes a decision for one request; its output is always re-validated by the arbiter.

    Implementations must be deterministic given their inputs (and any seed they were built with),
    so that runs replay exactly. `context.allow_revision` is False in FCFS mode: a PLAN is then refused.
    """

    name: str

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal: ...


class RulesReasoner:
    """ACK when the validator passes; on conflicts the best validated revision (PLAN); NACK otherwise.

    Malformed or infeasible plans are not repaired: NACK with the validator's reasons. In FCFS mode
    (no revision) a conflict is a NACK.
    """

    name = "rules"
    validates_itself = True  # its ACK/PLAN verdicts come from this package's validator on the same inputs

    def __init__(self, weights: UtilityWeights | None = None, max_candidates: int = MAX_CANDIDATES) -> None:
        self.weights = weights or UtilityWeights()
        self.max_candidates = max_candidates

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        verdict = check(request, context, limits).verdict
        if verdict.ok:
            others = ({p.vehicle_id for p in context.active_plans} | set(context.bsms)) - {request.vehicle_id}
            return Proposal(
                kind="ACK",
                plan=request.plan,
                rationale=f"approved as proposed: well-formed and conflict-free against {len(others)} other vehicle(s)",
                verdict=verdict,
                final_verdict=verdict,
            )
        rejected = "rejected: " + "; ".join(verdict.reasons)
        if not verdict.conflicts_with:
            return Proposal(kind="NACK", plan=None, rationale=rejected, verdict=verdict)
        if not context.allow_revision:
            return Proposal(kind="NACK", plan=None, rationale=rejected + " (FCFS: no revision)", verdict=verdict)
        result = revise(request, context.for_revision(), limits, self.weights, max_candidates=self.max_candidates)
        if result.best is None:
            blockers = sorted(set(verdict.conflicts_with) | set(result.blocking))
            return Proposal(
                kind="NACK",
                plan=None,
                rationale=(
                    f"{rejected}; no revision among {result.tried} candidate(s) passed the validator "
                    f"(conflicts with {', '.join(blockers)})"
                ),
                verdict=ValidatorVerdict(ok=False, reasons=verdict.reasons, conflicts_with=tuple(blockers)),
            )
        best = result.best
        return Proposal(
            kind="PLAN",
            plan=finalize(best),
            rationale=(
                f"revised: {best.candidate.label} (U={best.utility:.2f}: mean speed {best.mean_speed_mps:.2f} m/s, "
                f"braking {best.braking}, proximity {best.proximity:.3f}; best of {len(result.finalists)} "
                f"validated among {result.tried} tried); the proposed plan had: {verdict.reasons[0]}"
            ),
            verdict=verdict,
            final_verdict=ValidatorVerdict(ok=True),
        )


REASONERS = ("rules", "llm")
