"""The `llm` reasoner: an OpenAI-compatible chat-completions client with JSON output, bounded, with a rules fallback."""

from __future__ import annotations

import hashlib
import json
import logging
import re
from dataclasses import dataclass
from typing import Literal

import httpx
from mindcavs_proto import IntentRequest, Plan
from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from .domain import ArbiterLimits, ArbitrationContext, Proposal, Reasoner, check, predict_others
from .settings import ArbiterSettings

log = logging.getLogger(__name__)

SYSTEM_PROMPT = """You are the arbitration agent of a MEC node coordinating connected vehicles on a highway \
(MIND-CAVs). Lane 1 is the leftmost lane. Decide ONE vehicle's request against the active plans and \
predicted states of the other vehicles.

Hard rules:
- Lexicographic priority: emergency class first, then earlier submission time, then vehicle id. Active \
plans in D were approved earlier and must not be disturbed: the requester adapts around them.
- Safety envelope: two vehicles sharing a lane (a lane-changing vehicle occupies both lanes for \
{lane_change_s} s) keep a centre distance of at least {length} m + {headway} s x follower speed; any two \
vehicles keep a Euclidean centre distance of at least {d_safe} m; |acceleration| <= {accel} m/s^2; speeds \
within the speed limit; at most one lane per primitive.
- Prefer plans that still reach the vehicle's goal lane. Allowed revisions: delay the lane change, change \
speed to open a gap, insert a hold or yield phase, split a multi-lane change.
- A deterministic validator checks your answer; an unsafe approval becomes NACK.

Answer with ONE JSON object and nothing else, exactly this schema:
{{"kind": "ACK" | "PLAN" | "NACK",
  "plan": null | {{"primitives": [{{"target_lane": int, "speed_mps": number, "hold_s": number}}, ...]}},
  "rationale": string (one or two sentences)}}
"plan" is required for PLAN (the revised plan, at most {max_primitives} primitives) and null otherwise. \
ACK approves the requested plan unchanged."""


class LLMOutput(BaseModel):
    """The JSON object the model must answer with."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["ACK", "PLAN", "NACK"]
    plan: Plan | None = None
    rationale: str

    @model_validator(mode="after")
    def _plan_iff_plan(self) -> LLMOutput:
        if self.kind == "PLAN" and self.plan is None:
            raise ValueError("kind PLAN needs a plan")
        return self


@dataclass(frozen=True)
class LLMConfig:
    """Endpoint and bounds of the llm reasoner."""

    url: str
    model: str
    api_key: str = ""
    timeout_s: float = 2.0
    max_tokens: int = 400

    @classmethod
    def from_settings(cls, settings: ArbiterSettings) -> LLMConfig:
        return cls(
            url=settings.llm_url,
            model=settings.llm_model,
            api_key=settings.llm_api_key.get_secret_value(),
            timeout_s=settings.llm_timeout_s,
            max_tokens=settings.llm_max_tokens,
        )

    @property
    def completions_url(self) -> str:
        url = self.url.rstrip("/")
        return url if url.endswith("/chat/completions") else f"{url}/chat/completions"


class LLMError(RuntimeError):
    """The endpoint did not give a usable answer (the message says why)."""


_FENCE = re.compile(r"^\s*```(?:json)?\s*(.*?)\s*```\s*$", re.DOTALL)


def parse_output(text: str) -> LLMOutput:
    """The model's answer as LLMOutput; ValueError when it is not exactly the schema (code fences are allowed)."""
    match = _FENCE.match(text)
    body = match.group(1) if match else text
    try:
        return LLMOutput.model_validate_json(body)
    except ValidationError as exc:
        raise ValueError(f"not the answer schema: {exc.errors()[0]['msg']}") from None


def proposal_from_output(text: str, reasoner_name: str = "llm") -> Proposal:
    """Turn a (recorded or fresh) model answer into a Proposal; ValueError if it does not parse."""
    out = parse_output(text)
    return Proposal(
        kind=out.kind, plan=out.plan, rationale=f"llm: {out.rationale}", reasoner=reasoner_name, raw_output=text
    )


def build_messages(request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> list[dict[str, str]]:
    """The chat messages for one request: the rules and schema, then the facts as JSON."""
    verdict = check(request, context, limits).verdict
    horizon_end = context.effective_step + int(round(request.plan.duration_s / context.dt_s))
    others = []
    for p in predict_others(context, limits, request.vehicle_id, horizon_end):
        occ = p.occupancy
        i = occ.index_of(context.effective_step)
        entry = {
            "vehicle_id": p.vehicle_id,
            "source": p.source,
            "x_m": round(float(occ.s_m[i]), 2),
            "speed_mps": round(float(occ.speed_mps[i]), 2),
            "lanes": sorted(occ.lanes_at(i)),
        }
        active = context.active_plan_of(p.vehicle_id)
        if active is not None:
            entry["active_plan"] = active.plan.model_dump(mode="json")["primitives"]
            entry["plan_start_sim_time_s"] = active.start_sim_time_s
        others.append(entry)
    facts = {
        "request": {
            "vehicle_id": request.vehicle_id,
            "submitted_sim_time_s": request.sim_time_s,
            "intent": request.intent.model_dump(mode="json"),
            "plan": request.plan.model_dump(mode="json")["primitives"],
            "state": {
                "x_m": request.observation.x_m,
                "lane": request.observation.lane,
                "speed_mps": request.observation.speed_mps,
            },
        },
        "plan_starts_at_sim_time_s": round(context.effective_step * context.dt_s, 3),
        "road": {"lanes_count": context.road.lanes_count, "speed_limit_mps": context.road.speed_limit_mps},
        "others": others,
        "validator_on_requested_plan": {"ok": verdict.ok, "reasons": list(verdict.reasons)},
        "revision_allowed": context.allow_revision,
    }
    system = SYSTEM_PROMPT.format(
        lane_change_s=limits.lane_change_s,
        length=limits.vehicle_length_m,
        headway=limits.min_headway_s,
        d_safe=limits.d_safe_m,
        accel=limits.accel_limit_mps2,
        max_primitives=limits.max_primitives,
    )
    return [
        {"role": "system", "content": system},
        {"role": "user", "content": json.dumps(facts, separators=(",", ":"))},
    ]


def request_seed(request: IntentRequest) -> int:
    """Sampling seed sent to the endpoint, derived from the run and request (same run, same seed)."""
    return int(hashlib.sha256(f"{request.run_id}:{request.request_id}".encode()).hexdigest()[:8], 16) % (2**31)


class LLMReasoner:
    """Asks an OpenAI-compatible chat endpoint; on timeout or an unusable answer, `fallback` decides instead.

    Requests use temperature 0, a seed derived from the run and request, `response_format` json_object
    and `max_tokens`. Whatever it answers is validated by the arbiter like any other proposal.
    """

    name = "llm"

    def __init__(self, config: LLMConfig, fallback: Reasoner, client: httpx.Client | None = None) -> None:
        self.config = config
        self.fallback = fallback
        self._client = client or httpx.Client()

    def close(self) -> None:
        self._client.close()

    def complete(self, messages: list[dict[str, str]], seed: int) -> str:
        """The content of the first choice; LLMError on timeout, HTTP error or a malformed response."""
        body = {
            "model": self.config.model,
            "messages": messages,
            "max_tokens": self.config.max_tokens,
            "temperature": 0,
            "seed": seed,
            "response_format": {"type": "json_object"},
        }
        headers = {"Authorization": f"Bearer {self.config.api_key}"} if self.config.api_key else {}
        try:
            response = self._client.post(
                self.config.completions_url, json=body, headers=headers, timeout=self.config.timeout_s
            )
        except httpx.TimeoutException:
            raise LLMError(f"timeout after {self.config.timeout_s:.1f} s") from None
        except httpx.HTTPError as exc:
            raise LLMError(f"endpoint unreachable: {type(exc).__name__}: {exc}") from None
        if response.status_code != 200:
            raise LLMError(f"endpoint answered HTTP {response.status_code}")
        try:
            content = response.json()["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise LLMError("response is not a chat completion") from None
        if not isinstance(content, str):
            raise LLMError("chat completion without text content")
        return content

    def propose(self, request: IntentRequest, context: ArbitrationContext, limits: ArbiterLimits) -> Proposal:
        content: str | None = None
        try:
            content = self.complete(build_messages(request, context, limits), request_seed(request))
            return proposal_from_output(content, self.name)
        except LLMError as exc:
            why = str(exc)
        except ValueError as exc:
            why = f"unparsable output ({exc})"
        log.warning("llm reasoner for %s: %s; falling back to %s", request.request_id, why, self.fallback.name)
        p = self.fallback.propose(request, context, limits)
        return Proposal(
            kind=p.kind,
            plan=p.plan,
            rationale=f"llm {why}; fell back to {self.fallback.name}: {p.rationale}",
            verdict=p.verdict,
            reasoner=f"llm->{self.fallback.name}",
            raw_output=content,
        )
