"""Arbiter core: the seeded latency model and effective steps are deterministic."""

from __future__ import annotations

import pytest
from mec_arbiter.domain import LatencyModel, effective_step

V = 11.1111


def test_same_seed_same_latencies_and_different_seed_different_ones():
    kinds = ["ACK", "PLAN", "NACK", "ACK"] * 5
    m1, m2, m3 = LatencyModel(42), LatencyModel(42), LatencyModel(43)
    s1 = [m1.sample(k) for k in kinds]
    assert s1 == [m2.sample(k) for k in kinds]
    assert s1 != [m3.sample(k) for k in kinds]
    assert s1[0] == LatencyModel(42).sample("ACK")  # the first draw does not depend on what follows


def test_latency_is_the_nominal_value_within_the_jitter():
    model = LatencyModel(0, ack_s=0.335, plan_s=0.690, nack_s=0.4, jitter_s=0.03)
    for _ in range(200):
        assert 0.305 - 1e-12 <= model.sample("ACK") <= 0.365 + 1e-12
        assert 0.660 - 1e-12 <= model.sample("PLAN") <= 0.720 + 1e-12
    assert LatencyModel(0, jitter_s=0.0).sample("NACK") == 0.335


def test_one_draw_serves_every_kind_of_the_same_decision():
    draw = LatencyModel(5).draw()
    assert draw.latency_s("PLAN") - draw.latency_s("ACK") == pytest.approx(0.690 - 0.335)


@pytest.mark.parametrize(
    ("decided", "latency_s", "submitted", "expected"),
    [(1, 0.335, 0, 4), (1, 0.36, 0, 5), (1, 0.69, 0, 8), (1, 0.0, 0, 2), (10, 0.05, 9, 11), (10, 0.05, 12, 14)],
)
def test_effective_step(decided, latency_s, submitted, expected):
    assert effective_step(decided, latency_s, 0.1, submitted) == expected


def test_arbiters_with_the_same_seed_give_the_same_effective_steps(build):
    def steps(seed):
        run = build.run_info(seed=seed)
        arb = build.arbiter(run=run, bsms=(build.bsm("V1", 1, 100.0), build.bsm("V2", 4, 100.0)))
        out = []
        for step in range(1, 30):
            batch = [
                build.request("V1", build.plan((1, V, 2.0)), 1, 100.0, step=step - 1, request_id=f"a{step}"),
                build.request("V2", build.plan((4, V, 2.0)), 4, 100.0, step=step - 1, request_id=f"b{step}"),
            ]
            out += [
                (d.vehicle_id, d.kind, d.effective_step, d.modelled_latency_s) for d, _ in arb.decide_batch(batch, step)
            ]
        return out

    first = steps(3)
    assert first == steps(3)
    assert len(first) == 2 * 29 and {kind for _, kind, _, _ in first} == {"ACK"}
    assert [lat for *_, lat in first] != [lat for *_, lat in steps(4)]


def test_the_rules_5g_profile_applies_every_kind_one_step_after_the_decision():
    from mec_arbiter.settings import ArbiterSettings

    params = ArbiterSettings(latency_profile="rules-5g").latency()
    assert (params.ack_s, params.plan_s, params.nack_s, params.jitter_s) == pytest.approx((0.1, 0.1, 0.1, 0.0))
    model = LatencyModel.from_params(7, params)
    for kind in ("ACK", "PLAN", "NACK"):
        # decided on the tick after submission (k + 1): it applies at k + 2, the earliest the protocol allows
        assert effective_step(decided_step=11, latency_s=model.sample(kind), dt_s=0.1, submitted_step=10) == 12


def test_the_default_profile_is_the_papers_and_explicit_latencies_override_a_profile():
    from mec_arbiter.settings import ArbiterSettings

    default = ArbiterSettings()
    assert default.latency_profile == "paper-vlm"
    assert (default.latency().ack_s, default.latency().plan_s) == (0.335, 0.690)
    mixed = ArbiterSettings(latency_profile="rules-5g", plan_latency_s=0.3).latency()
    assert (mixed.ack_s, mixed.plan_s) == pytest.approx((0.1, 0.3))
    # the records say which latencies were in force: a profile that changes them changes config_version
    assert ArbiterSettings(latency_profile="rules-5g").config_version() != default.config_version()


def test_an_unknown_latency_profile_is_refused_naming_the_setting(monkeypatch):
    from mec_arbiter.settings import ArbiterSettings
    from pydantic import ValidationError

    monkeypatch.setenv("ARBITER_LATENCY_PROFILE", "lte")
    with pytest.raises(ValidationError, match="latency_profile"):
        ArbiterSettings()
