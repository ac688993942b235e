"""Algorithm 1 for one request: the reasoner proposes, the validator has the last word (an `Arbitration`)."""

from __future__ import annotations

from dataclasses import dataclass

from mindcavs_proto import DecisionKind, IntentRequest, Plan, ValidatorVerdict

from .context import ArbiterLimits, ArbitrationContext
from .reasoner import Reasoner
from .validator import validate

VALIDATOR_SUFFIX = "; rejected by safety validator"
ARBITER_REASONER = "arbiter"  # decisions the node made itself (late, unlisted, run over): no arbitration ran


@dataclass(frozen=True)
class Arbitration:
    """What Algorithm 1 made of one request: the kind, the approved plan, rationale, verdict, who decided."""

    kind: DecisionKind
    plan: Plan | None
    rationale: str
    verdict: ValidatorVerdict
    reasoner: str | None = None
    raw_output: str | None = None


def arbitrate(
    request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits, reasoner: Reasoner
) -> Arbitration:
    """Algorithm 1 for one request: the reasoner proposes, the deterministic validator has the last word.

    `context` is at the ACK effective step, with `revision_effective_step` set for a PLAN. Pure given a
    deterministic reasoner (the arbiter and `redecide` both call this).
    """
    proposal = reasoner.propose(request, context, limits)
    kind, plan, rationale, verdict = proposal.kind, proposal.plan, proposal.rationale, proposal.verdict
    if kind == "ACK":
        plan = request.plan  # ACK approves the plan as proposed, whatever else the reasoner returned
    if kind == "PLAN" and plan is None:
        kind, rationale = "NACK", f"{rationale}; reasoner proposed PLAN without a plan"
    if kind == "PLAN" and not context.allow_revision:
        kind, plan, rationale = "NACK", None, f"{rationale}; revisions are not allowed in FCFS mode"
    approved: Plan | None = None
    if kind in ("ACK", "PLAN"):
        assert plan is not None
        final_context = context if kind == "ACK" else context.for_revision()
        if getattr(reasoner, "validates_itself", False) and proposal.final_verdict is not None:
            verdict = proposal.final_verdict  # the same validator already ran on this plan and context
        else:
            verdict = validate(request, final_context, limits, plan=plan, revised=kind == "PLAN")
        if verdict.ok:
            approved = plan
        else:
            kind = "NACK"
            rationale = f"{rationale}{VALIDATOR_SUFFIX}: {'; '.join(verdict.reasons)}"
    if verdict is None:
        verdict = ValidatorVerdict(ok=False, reasons=(rationale,))
    return Arbitration(kind, approved, rationale, verdict, proposal.reasoner, proposal.raw_output)
