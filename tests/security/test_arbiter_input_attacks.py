"""Attacks on the arbiter's inputs, over a real router against a real arbiter process: each is refused, counted,
logged once per offender, and the arbiter keeps serving."""

from __future__ import annotations

import json
import queue

from mindcavs_proto import RunInfo
from mindcavs_proto.bus import publish

from ._attack import RawQuery, rss_mb, status

HUGE_STEP = 10**7


def _raw(request, **changes) -> bytes:
    body = request.model_dump(mode="json")
    body.update(changes)
    return json.dumps(body).encode()


def _still_serving(zenoh_session, arb, wire, run, step: int) -> None:
    """A well-formed request of `step` is decided (ACK or PLAN)."""
    replies = wire.Replies()
    good = wire.request(run, "V1", (2,), step=step, request_id=f"good-{step}")
    replies.send(zenoh_session, arb.keys, good)
    publish(zenoh_session, arb.keys.tick(), wire.tick(run, step + 1, requests_closed=(good.request_id,)))
    request_id, decision, error = replies.get()
    assert error is None and request_id == good.request_id and decision.kind in ("ACK", "PLAN"), (decision, error)
    assert arb.proc.poll() is None


def test_a_listed_request_with_step_ten_million_is_refused_and_allocates_nothing(
    zenoh_session, arbiter_process, wire, spaced_run
):
    """Old code: the decision sized its occupancy arrays by the client's step (~1 GB of RSS for 10**7)."""
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    _still_serving(zenoh_session, arb, wire, spaced_run, 0)  # warm: imports and first decision done
    before_mb = rss_mb(arb.proc.pid)
    request = wire.request(spaced_run, "V1", (2,), step=1, request_id="huge")
    attack = RawQuery(zenoh_session, arb.keys.arbiter_request("V1"), _raw(request, step=HUGE_STEP))
    # a compromised agent names the request in its control: the conductor lists it
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 2, requests_closed=("huge",)))
    kind, answer = attack.wait(60.0)
    after_mb = rss_mb(arb.proc.pid)
    print(json.dumps({"rss_before_mb": round(before_mb, 1), "rss_after_mb": round(after_mb, 1)}))
    assert kind == "error" and answer.code == "refused" and "tick window" in answer.message, answer
    assert after_mb - before_mb < 50.0, (before_mb, after_mb)
    assert status(zenoh_session, arb.keys).refusals.get("step_outside_window") == 1
    _still_serving(zenoh_session, arb, wire, spaced_run, 2)


def test_an_unlisted_request_outside_the_tick_window_is_refused_at_once(
    zenoh_session, arbiter_process, wire, spaced_run
):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    request = wire.request(spaced_run, "V1", (2,), step=0, request_id="ahead")
    # (a step a little ahead is held: this process's tick stream may lag the vehicles'; this one is no step of
    # the run's clock at all)
    kind, answer = RawQuery(zenoh_session, arb.keys.arbiter_request("V1"), _raw(request, step=10**4)).wait(8.0)
    assert kind == "error" and answer.code == "refused" and "outside the current tick window [0, 600]" in answer.message


def test_a_request_on_another_vehicles_key_is_refused(zenoh_session, arbiter_process, wire, spaced_run):
    """Old code: V1's body sent on `request/V2` was decided (a PLAN for V1, asked by whoever holds V2's key)."""
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    attacks = [
        RawQuery(zenoh_session, arb.keys.arbiter_request("V2"),
                 _raw(wire.request(spaced_run, "V1", (2,), request_id=f"forged-{i}")))
        for i in range(3)
    ]
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=("forged-0",)))
    for attack in attacks:
        kind, answer = attack.wait()
        assert kind == "error" and answer.code == "refused", answer
        assert "key of 'V2' names vehicle 'V1'" in answer.message
    assert status(zenoh_session, arb.keys).refusals.get("vehicle_mismatch") == 3
    _still_serving(zenoh_session, arb, wire, spaced_run, 1)
    log = arb.log()
    assert log.count("WARNING mec_arbiter: refused vehicle_mismatch from V2") == 1, log  # logged once, counted always


def test_coerced_types_on_the_wire_are_refused(zenoh_session, arbiter_process, wire, spaced_run):
    """Old code: `"step": true` was read as step 1 (and `"lane": "2"` as lane 2)."""
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    request = wire.request(spaced_run, "V1", (2,), request_id="coerced")
    body = request.model_dump(mode="json")
    cases = {
        "bool step": _raw(request, step=True),
        "string step": _raw(request, step="0"),
        "string lane": json.dumps(body | {"observation": body["observation"] | {"lane": "2"}}).encode(),
        "float step": _raw(request, step=0.0),
    }
    for name, payload in cases.items():
        kind, answer = RawQuery(zenoh_session, arb.keys.arbiter_request("V1"), payload).wait(8.0)
        assert kind == "error" and answer.code == "malformed_request", (name, answer)
    assert status(zenoh_session, arb.keys).refusals.get("malformed") == len(cases)
    _still_serving(zenoh_session, arb, wire, spaced_run, 0)


def test_emergency_class_is_refused_to_a_vehicle_the_scenario_does_not_declare_emergency(
    zenoh_session, arbiter_process, wire, spaced_run
):
    """Old code: anyone could claim `priority_class: "emergency"` and be decided first."""
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    request = wire.request(spaced_run, "V1", (2,), request_id="siren")
    claim = request.model_copy(update={"intent": request.intent.model_copy(update={"priority_class": "emergency"})})
    attack = RawQuery(zenoh_session, arb.keys.arbiter_request("V1"), _raw(claim))
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=("siren",)))
    kind, answer = attack.wait()
    assert kind == "error" and answer.code == "refused" and "emergency" in answer.message, answer
    assert status(zenoh_session, arb.keys).refusals.get("emergency_not_permitted") == 1


def test_emergency_class_is_decided_for_a_vehicle_the_scenario_declares_emergency(
    zenoh_session, arbiter_process, wire, spaced_run
):
    arb = arbiter_process
    vehicles = tuple(
        v.model_copy(update={"priority_class": "emergency"}) if v.vehicle_id == "V1" else v
        for v in spaced_run.scenario.vehicles
    )
    run = RunInfo(run_id="it-run-siren", scenario=spaced_run.scenario.model_copy(update={"vehicles": vehicles}),
                  mode="mind", seed=11)
    publish(zenoh_session, arb.keys.tick(), wire.tick(run, 0, first=True))
    request = wire.request(run, "V1", (2,), request_id="siren")
    claim = request.model_copy(update={"intent": request.intent.model_copy(update={"priority_class": "emergency"})})
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, claim)
    publish(zenoh_session, arb.keys.tick(), wire.tick(run, 1, requests_closed=("siren",)))
    _, decision, error = replies.get()
    assert error is None and decision.kind in ("ACK", "PLAN"), (decision, error)


def _records(audit: queue.Queue, wait_s: float) -> list:
    out = []
    try:
        while True:
            out.append(audit.get(timeout=wait_s))
    except queue.Empty:
        return out


def test_a_flood_of_unlisted_requests_seals_only_the_vehicles_budget(
    zenoh_session, arbiter_process, wire, spaced_run
):
    """Old code: each of N requests no tick listed was sealed as a NACK into the real chain (N records)."""
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    flood = [
        RawQuery(zenoh_session, arb.keys.arbiter_request("V1"),
                 _raw(wire.request(spaced_run, "V1", (2,), request_id=f"flood-{i}")), timeout_s=30.0)
        for i in range(40)
    ]
    answers = [q.wait(40.0) for q in flood]  # held until ARBITER_UNLISTED_TIMEOUT_S, then answered
    nacks = [a for kind, a in answers if kind == "decision"]
    refused = [a for kind, a in answers if kind == "error"]
    assert len(nacks) <= 4 and all(a.kind == "NACK" for a in nacks), nacks
    assert all(a.code == "refused" for a in refused), refused
    sealed = [r for r in _records(arb.audit, 2.0) if r.request_id.startswith("flood-")]
    assert len(sealed) == len(nacks) <= 4
    counts = status(zenoh_session, arb.keys).refusals
    assert counts.get("unlisted_rate", 0) + counts.get("too_many_held", 0) == len(refused) >= 36
    _still_serving(zenoh_session, arb, wire, spaced_run, 0)
