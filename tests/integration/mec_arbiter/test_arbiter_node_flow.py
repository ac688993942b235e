"""Arbiter node over a real router: lockstep request flow, audit records, status, errors, shutdown."""

from __future__ import annotations

import json
import queue
import signal
import time

import pytest
from mindcavs_proto import ArbiterStatus, ErrorReply, compute_hash, decode
from mindcavs_proto.bus import QueryError, publish, query


def _decide_one(session, arb, wire, run, request, step=0, replies=None):
    """Send `request` during step `step`, close the step with the next tick, return the answer."""
    replies = replies or wire.Replies()
    replies.send(session, arb.keys, request)
    publish(session, arb.keys.tick(), wire.tick(run, step + 1, requests_closed=(request.request_id,)))
    return replies.get()


def test_request_is_held_until_its_step_closes_then_acked_and_audited(zenoh_session, arbiter_process, wire, spaced_run):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    request = wire.request(spaced_run, "V1", (2, 3, 4))
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, request)
    with pytest.raises(queue.Empty):
        replies.get(timeout_s=0.5)  # no answer before the tick that closes step 0
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=(request.request_id,)))
    request_id, decision, error = replies.get()
    assert error is None, error
    assert (request_id, decision.kind, decision.vehicle_id, decision.mec_id) == ("V1-0", "ACK", "V1", arb.mec_id)
    assert decision.decided_step == 1 and decision.effective_step >= 2
    assert decision.approved_plan == request.plan and decision.verdict.ok

    record = arb.audit.get(timeout=5.0)
    assert (record.request_id, record.kind, record.seq, record.record_id) == ("V1-0", "ACK", 0, f"{arb.mec_id}:0")
    assert record.hash == compute_hash(record) and record.effective_step == decision.effective_step

    status = query(zenoh_session, arb.keys.arbiter_status() + f"?run_id={spaced_run.run_id}", None, ArbiterStatus, 5.0)
    assert isinstance(status, ArbiterStatus)
    assert status.run_id == spaced_run.run_id and status.decisions["ACK"] == 1 and status.active_plans == 1


def test_garbage_gets_an_error_reply_and_the_next_request_is_still_served(
    zenoh_session, arbiter_process, wire, spaced_run
):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    replies = list(zenoh_session.get(arb.keys.arbiter_request("V1"), payload=b"\xff{not json", timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None
    error = decode(ErrorReply, replies[0].err.payload.to_bytes())
    assert error.code == "malformed_request" and "IntentRequest" in error.message

    wrong_shape = wire.request(spaced_run, "V1", (2,)).model_dump(mode="json") | {"plan": {"primitives": []}}
    replies = list(zenoh_session.get(arb.keys.arbiter_request("V1"), payload=encode_json(wrong_shape), timeout=5.0))
    assert (
        replies[0].err is not None and decode(ErrorReply, replies[0].err.payload.to_bytes()).code == "malformed_request"
    )

    _, decision, error = _decide_one(zenoh_session, arb, wire, spaced_run, wire.request(spaced_run, "V1", (2,)))
    assert error is None and decision.kind == "ACK"


@pytest.mark.parametrize("arbiter_process", [{"ARBITER_UNKNOWN_RUN_WAIT_S": "0.3"}], indirect=True)
def test_request_for_an_unknown_run_gets_unknown_run(zenoh_session, arbiter_process, wire, s1_run):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 0, first=True))
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, wire.request(s1_run, "V1", (2,), run_id="no-such-run"))
    _, decision, error = replies.get()
    assert decision is None and isinstance(error, QueryError) and error.error.code == "unknown_run"


def test_conflicting_requests_of_one_step_are_decided_in_priority_order(zenoh_session, arbiter_process, wire, s1_run):
    # S1 start: V1 in lane 1 at x=56, V2 in lane 2 at x=50. V1 moving through lane 2 right in front of V2
    # (6 m) breaks the headway: V1 gets a revision; V2 is then decided against V1's approved plan.
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 0, first=True))
    replies = wire.Replies()
    v1 = wire.request(s1_run, "V1", (2, 3))
    v2 = wire.request(s1_run, "V2", (3,), speed_mps=13.8)
    for r in (v2, v1):
        replies.send(zenoh_session, arb.keys, r)
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 1, requests_closed=(v2.request_id, v1.request_id)))
    answers = {rid: d for rid, d, _ in (replies.get(), replies.get())}
    assert answers["V1-0"].kind == "PLAN" and "headway 6.0 m" in answers["V1-0"].rationale
    assert answers["V2-0"].kind in ("ACK", "PLAN", "NACK")
    records = [arb.audit.get(timeout=5.0), arb.audit.get(timeout=5.0)]
    assert [(r.vehicle_id, r.seq) for r in records] == [("V1", 0), ("V2", 1)]  # priority order, not arrival
    assert records[1].prev_hash == records[0].hash
    assert [p.vehicle_id for p in records[1].context] == ["V1"]  # V2 was decided against V1's approved plan


def test_final_tick_nacks_requests_no_tick_listed(zenoh_session, arbiter_process, wire, s1_run):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 0, first=True))
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, wire.request(s1_run, "V1", (2,)))
    time.sleep(0.3)
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 1, final=True))
    _, decision, error = replies.get()
    assert error is None and decision.kind == "NACK" and "run ended" in decision.rationale
    assert arb.audit.get(timeout=5.0).kind == "NACK"


def test_tick_before_its_request_waits_for_the_request(zenoh_session, arbiter_process, wire, spaced_run):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    request = wire.request(spaced_run, "V1", (2,))
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=(request.request_id,)))
    time.sleep(0.3)  # the arbiter is now waiting (bounded by ARBITER_BATCH_WAIT_S = 2 s) for the listed request
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, request)
    _, decision, error = replies.get()
    assert error is None and decision.kind == "ACK" and decision.decided_step == 1


@pytest.mark.parametrize(
    "arbiter_process", [{"ARBITER_BATCH_WAIT_S": "0.2", "ARBITER_UNLISTED_TIMEOUT_S": "0.5"}], indirect=True
)
def test_late_and_unlisted_requests_are_nacked(zenoh_session, arbiter_process, wire, s1_run):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 0, first=True))
    late = wire.request(s1_run, "V1", (2,))
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 1, requests_closed=(late.request_id,)))
    time.sleep(0.6)  # longer than the batch wait: step 0 is decided without it
    replies = wire.Replies()
    replies.send(zenoh_session, arb.keys, late)
    _, decision, error = replies.get()
    assert error is None and decision.kind == "NACK" and "after its batch was decided" in decision.rationale

    unlisted = wire.request(s1_run, "V2", (1,), step=1)
    replies.send(zenoh_session, arb.keys, unlisted)  # no tick will ever list it
    _, decision, error = replies.get()
    assert error is None and decision.kind == "NACK" and "no tick listed the request" in decision.rationale
    assert [arb.audit.get(timeout=5.0).seq for _ in range(2)] == [0, 1]


def test_sigterm_exits_zero_quickly(zenoh_session, arbiter_process, wire):
    arb = arbiter_process
    started = time.monotonic()
    arb.proc.send_signal(signal.SIGTERM)
    assert arb.proc.wait(timeout=10.0) == 0, arb.log()
    assert time.monotonic() - started < 5.0
    assert "stopping" in arb.log()


def encode_json(data: dict) -> bytes:
    return json.dumps(data).encode("utf-8")


def test_each_decided_batch_is_announced_with_its_directives(zenoh_session, arbiter_process, wire, spaced_run):
    from mindcavs_proto import BatchDecided
    from mindcavs_proto.bus import subscribe

    arb = arbiter_process
    notices: queue.Queue = queue.Queue()
    sub = subscribe(zenoh_session, arb.keys.arbiter_batch_decided(), BatchDecided, lambda m, _k: notices.put(m))
    try:
        time.sleep(0.3)  # the subscriber is known to the router before the tick goes out
        publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
        request = wire.request(spaced_run, "V1", (2, 3, 4))
        _, decision, error = _decide_one(zenoh_session, arb, wire, spaced_run, request)
        assert error is None and decision.kind == "ACK" and decision.directive_ids == ()
        notice = notices.get(timeout=5.0)
        assert (notice.run_id, notice.step, notice.mec_id, notice.directives) == (spaced_run.run_id, 0, arb.mec_id, ())
    finally:
        sub.undeclare()
