"""The llm reasoner against a local chat-completions STAND-IN (tests/.../llm_standin.py): ACK, PLAN, garbage,
timeout and an unsafe ACK that the validator overrides; then the same client inside the arbiter process."""

from __future__ import annotations

import pytest
from mec_arbiter.domain import VALIDATOR_SUFFIX, ArbiterLimits, RulesReasoner
from mec_arbiter.llm import LLMConfig, LLMReasoner
from mec_arbiter.service import ArbiterService
from mindcavs_proto.bus import publish

from .conftest import MEC_ID, start_arbiter, stop, wait_alive
from .llm_standin import StandIn


@pytest.fixture
def standin(free_port):
    with StandIn(free_port(), slow_s=2.0) as server:
        yield server


def _arbiter(standin, model: str, run, timeout_s: float = 1.0) -> ArbiterService:
    reasoner = LLMReasoner(
        LLMConfig(url=standin.url, model=model, timeout_s=timeout_s, max_tokens=200), RulesReasoner()
    )
    arb = ArbiterService("mec-llm", reasoner, ArbiterLimits(), "test", d_safe_from_scenario=True)
    arb.start_run(run)
    return arb


def _decide(arb, wire, run, lanes=(2, 3)):
    arb.on_tick(wire.tick(run, 1))
    ((decision, record),) = arb.decide_batch([wire.request(run, "V1", lanes)], decided_step=1)
    return decision, record


def test_llm_ack_is_validated_and_approved(standin, wire, spaced_run):
    decision, record = _decide(_arbiter(standin, "standin-ack", spaced_run), wire, spaced_run)
    assert decision.kind == "ACK" and decision.reasoner == "llm" and record.reasoner == "llm"
    assert decision.rationale == "llm: stand-in: approve as proposed"
    body = standin.requests[-1]
    assert body["response_format"] == {"type": "json_object"} and body["max_tokens"] == 200
    assert body["temperature"] == 0 and isinstance(body["seed"], int)
    assert "exactly this schema" in body["messages"][0]["content"]


def test_llm_plan_is_validated_and_approved_as_a_revision(standin, wire, spaced_run):
    decision, _ = _decide(_arbiter(standin, "standin-plan", spaced_run), wire, spaced_run)
    assert decision.kind == "PLAN" and decision.reasoner == "llm"
    assert decision.approved_plan.primitives[0].target_lane == 1 and decision.approved_plan.primitives[0].hold_s == 1.0


def test_garbage_output_falls_back_to_rules_and_says_so(standin, wire, spaced_run):
    decision, record = _decide(_arbiter(standin, "standin-garbage", spaced_run), wire, spaced_run)
    assert decision.kind == "ACK"  # what the rules reasoner decides here
    assert decision.reasoner == "llm->rules" and record.reasoner == "llm->rules"
    assert decision.rationale.startswith("llm unparsable output") and "fell back to rules" in decision.rationale


def test_slow_endpoint_times_out_and_falls_back_to_rules(standin, wire, spaced_run):
    decision, _ = _decide(_arbiter(standin, "standin-slow", spaced_run, timeout_s=0.3), wire, spaced_run)
    assert decision.kind == "ACK" and decision.reasoner == "llm->rules"
    assert decision.rationale.startswith("llm timeout after 0.3 s; fell back to rules")


def test_unsafe_llm_ack_is_overridden_to_nack_by_the_validator(standin, wire, s1_run):
    # S1: V2 is 6 m behind V1 in lane 2; V1's direct change into lane 2 breaks the headway.
    decision, record = _decide(_arbiter(standin, "standin-unsafe-ack", s1_run), wire, s1_run)
    assert decision.kind == "NACK" and decision.reasoner == "llm"
    assert VALIDATOR_SUFFIX in decision.rationale and "headway 6.0 m" in decision.rationale
    assert not decision.verdict.ok and decision.verdict.conflicts_with == ("V2",)
    assert record.approved_plan is None


def test_malformed_llm_plan_is_refused_by_the_validator(standin, wire, spaced_run):
    decision, _ = _decide(_arbiter(standin, "standin-bad-plan", spaced_run), wire, spaced_run)
    assert decision.kind == "NACK" and "more than one lane at once" in decision.rationale


def test_arbiter_process_with_the_llm_reasoner(standin, zenoh_settings, zenoh_session, tmp_path, wire, spaced_run):
    from mindcavs_proto import Keys

    keys = Keys(zenoh_settings.region)
    proc = start_arbiter(
        zenoh_settings,
        tmp_path / "llm.log",
        ARBITER_REASONER="llm",
        ARBITER_LLM_URL=standin.url,
        ARBITER_LLM_MODEL="standin-ack",
        ARBITER_LLM_TIMEOUT_S="10.0",  # generous: a loaded CI machine must not turn this into a fallback
    )
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        publish(zenoh_session, keys.tick(), wire.tick(spaced_run, 0, first=True))
        replies = wire.Replies()
        req = wire.request(spaced_run, "V1", (2,))
        replies.send(zenoh_session, keys, req)
        publish(zenoh_session, keys.tick(), wire.tick(spaced_run, 1, requests_closed=(req.request_id,)))
        _, decision, error = replies.get()
        assert error is None and decision.kind == "ACK" and decision.reasoner == "llm"
        assert any(b.get("model") == "standin-ack" for b in standin.requests)
    finally:
        assert stop(proc) == 0
