"""Build the configured reasoner: `rules` (deterministic, default) or `llm` (OpenAI-compatible endpoint)."""

from __future__ import annotations

from .domain import REASONERS, Reasoner, RulesReasoner
from .settings import ArbiterSettings


def make_reasoner(settings: ArbiterSettings) -> Reasoner:
    """The reasoner named by `settings.reasoner`; ValueError naming the known ones otherwise."""
    if settings.reasoner == "rules":
        return RulesReasoner(max_candidates=settings.max_candidates)
    if settings.reasoner == "llm":
        from .llm import LLMConfig, LLMReasoner

        return LLMReasoner(LLMConfig.from_settings(settings), RulesReasoner(max_candidates=settings.max_candidates))
    raise ValueError(f"unknown reasoner {settings.reasoner!r}; known: {', '.join(REASONERS)}")
