"""Seeded model of the V2X + compute latency of a decision, in sim time (paper §V-D), and its effective step."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from mindcavs_proto import DecisionKind


@dataclass(frozen=True)
class LatencyParams:
    """Nominal end-to-end latency per decision kind and the half-width of the uniform jitter around it."""

    ack_s: float = 0.335  # paper §V-D: 270 + 10 + 45 + 10 ms
    plan_s: float = 0.690  # paper §V-D: 270 + 10 + 400 + 10 ms
    nack_s: float = 0.335  # a NACK is as short as an ACK (one token)
    jitter_s: float = 0.03

    def nominal_s(self, kind: DecisionKind) -> float:
        return {"ACK": self.ack_s, "PLAN": self.plan_s, "NACK": self.nack_s}[kind]


# The 5G figures of paper §V-D: one radio hop each way.
UPLINK_5G_S = 0.010  # [s]
DOWNLINK_5G_S = 0.010  # [s]
# What the rules reasoner may spend on one decision: three times its measured compute p99 at 200 plans
# (6.7 ms, `mindcavs bench arbiter`), so a loaded edge still meets it.
RULES_DECISION_BUDGET_S = 0.020  # [s]
PROFILE_STEP_S = 0.1  # [s] the lockstep's step: a decision cannot apply between two steps


def rules_5g_params(step_s: float = PROFILE_STEP_S) -> LatencyParams:
    """The rules reasoner over 5G: uplink + decision budget + downlink, rounded up to whole steps, no jitter.

    The jitter of a 40 ms path is far below one step, so rounding up absorbs it: every decision kind applies
    one step after it is decided.
    """
    total_s = UPLINK_5G_S + RULES_DECISION_BUDGET_S + DOWNLINK_5G_S
    whole_s = math.ceil(total_s / step_s - 1e-9) * step_s
    return LatencyParams(ack_s=whole_s, plan_s=whole_s, nack_s=whole_s, jitter_s=0.0)


# Named latency profiles: `paper-vlm` is the paper's VLM figures (Table I), `rules-5g` what this project's
# deterministic reasoner costs on a 5G edge.
LATENCY_PROFILES: dict[str, LatencyParams] = {"paper-vlm": LatencyParams(), "rules-5g": rules_5g_params()}


@dataclass(frozen=True)
class LatencyDraw:
    """One decision's draw: the same jitter applies whichever kind the decision turns out to be."""

    params: LatencyParams
    jitter_s: float

    def latency_s(self, kind: DecisionKind) -> float:
        return max(0.0, self.params.nominal_s(kind) + self.jitter_s)


class LatencyModel:
    """Latency per decision from numpy's default_rng(seed); one draw per decision, in decision order.

    Jitter is uniform in [-jitter_s, +jitter_s] (bounded, so the worst case is known). Because every
    decision consumes exactly one draw, whatever its outcome, the same seed and the same decisions in
    the same order give the same latencies.
    """

    def __init__(
        self,
        seed: int,
        ack_s: float = 0.335,
        plan_s: float = 0.690,
        nack_s: float = 0.335,
        jitter_s: float = 0.03,
    ) -> None:
        self.params = LatencyParams(ack_s=ack_s, plan_s=plan_s, nack_s=nack_s, jitter_s=jitter_s)
        self._rng = np.random.default_rng(seed)
        self.draws = 0  # how many draws were consumed (a restarted arbiter skips this many)

    @classmethod
    def from_params(cls, seed: int, params: LatencyParams) -> LatencyModel:
        return cls(seed, params.ack_s, params.plan_s, params.nack_s, params.jitter_s)

    def draw(self) -> LatencyDraw:
        """Consume one draw for the next decision."""
        half_width_s = self.params.jitter_s
        jitter_s = float(self._rng.uniform(-half_width_s, half_width_s)) if half_width_s > 0 else 0.0
        self.draws += 1
        return LatencyDraw(self.params, jitter_s)

    def skip(self, n: int) -> None:
        """Consume `n` draws (resume the stream where a previous process of the same run left it)."""
        for _ in range(n):
            self.draw()

    def sample(self, kind: DecisionKind) -> float:
        """Modelled latency of the next decision, of the given kind (consumes one draw)."""
        return self.draw().latency_s(kind)


def effective_step(decided_step: int, latency_s: float, dt_s: float, submitted_step: int) -> int:
    """Step from which a decision applies: after the modelled latency, and never before submitted + 2."""
    return max(submitted_step + 2, decided_step + round(latency_s / dt_s))
