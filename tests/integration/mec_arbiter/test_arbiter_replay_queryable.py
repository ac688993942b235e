"""The arbiter's replay queryable over a real router: a recorded decision sent back as its AuditRecord is re-decided
identically, bad input gets an ErrorReply, and replaying never touches the live arbiter."""

from __future__ import annotations

from mindcavs_proto import ArbiterStatus, AuditRecord, Decision, ErrorReply, decode, encode
from mindcavs_proto.bus import QueryError, publish, query


def _status(session, keys) -> ArbiterStatus:
    status = query(session, keys.arbiter_status(), None, ArbiterStatus, timeout_s=5.0)
    assert status is not None
    return status


def _replay(session, keys, record: AuditRecord) -> Decision:
    decision = query(session, keys.arbiter_replay(), record, Decision, timeout_s=10.0)
    assert decision is not None, "no reply from the replay queryable"
    return decision


def _replay_error(session, keys, payload: bytes) -> ErrorReply:
    replies = list(session.get(keys.arbiter_replay(), payload=payload, timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None
    return decode(ErrorReply, replies[0].err.payload.to_bytes())


def test_a_recorded_decision_replays_identically_and_leaves_the_live_arbiter_alone(
    zenoh_session, arbiter_process, wire, s1_run
):
    # S1: V1 (lane 1, x=56) through lane 2 right in front of V2 (x=50): V1 is revised, V2 then decided against it.
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 0, first=True))
    replies = wire.Replies()
    v1 = wire.request(s1_run, "V1", (2, 3, 4))
    v2 = wire.request(s1_run, "V2", (1,))
    for request in (v1, v2):
        replies.send(zenoh_session, arb.keys, request)
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 1, requests_closed=(v1.request_id, v2.request_id)))
    live = {}
    for _ in range(2):
        request_id, decision, error = replies.get()
        assert error is None, error
        live[request_id] = decision
    records = [arb.audit.get(timeout=10.0), arb.audit.get(timeout=10.0)]
    assert {r.request_id for r in records} == set(live)
    assert {d.kind for d in live.values()} & {"PLAN", "NACK"}  # not a trivial ACK-only case
    before = _status(zenoh_session, arb.keys)

    for record in records:
        assert record.replay is not None
        again = _replay(zenoh_session, arb.keys, record)
        recorded = live[record.request_id]
        assert (again.kind, again.approved_plan, again.effective_step, again.verdict) == (
            recorded.kind,
            recorded.approved_plan,
            recorded.effective_step,
            recorded.verdict,
        )
        assert (again.kind, again.approved_plan, again.effective_step, again.verdict) == (
            record.kind,
            record.approved_plan,
            record.effective_step,
            record.verdict,
        )
        # Replaying it again, and in the other order, changes nothing: replay is pure.
        assert _replay(zenoh_session, arb.keys, record) == again

    assert _status(zenoh_session, arb.keys) == before  # no decision counted, D unchanged
    assert arb.audit.empty()  # a replay is not a decision: nothing audited
    # The live arbiter goes on where it was: the next decision is the next record of the chain.
    v1_later = wire.request(s1_run, "V1", (1,), step=1, request_id="V1-1")
    replies.send(zenoh_session, arb.keys, v1_later)
    publish(zenoh_session, arb.keys.tick(), wire.tick(s1_run, 2, requests_closed=(v1_later.request_id,)))
    _, decision, error = replies.get()
    assert error is None and decision is not None
    nxt = arb.audit.get(timeout=10.0)
    assert nxt.seq == max(r.seq for r in records) + 1 and nxt.prev_hash == max(records, key=lambda r: r.seq).hash


def test_bad_replay_input_gets_an_error_reply_and_the_queryable_keeps_serving(
    zenoh_session, arbiter_process, wire, spaced_run
):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    replies = wire.Replies()
    v1 = wire.request(spaced_run, "V1", (2, 3))
    replies.send(zenoh_session, arb.keys, v1)
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=(v1.request_id,)))
    _, decision, error = replies.get()
    assert error is None and decision.kind == "ACK"
    record = arb.audit.get(timeout=10.0)

    garbage = _replay_error(zenoh_session, arb.keys, b"\xff not an audit record")
    assert garbage.code == "malformed_request" and "AuditRecord" in garbage.message
    request_instead = _replay_error(zenoh_session, arb.keys, encode(v1))
    assert request_instead.code == "malformed_request"
    bare = _replay_error(zenoh_session, arb.keys, encode(record.model_copy(update={"replay": None})))
    assert bare.code == "malformed_request" and "no replay context" in bare.message
    try:
        query(zenoh_session, arb.keys.arbiter_replay(), None, Decision, timeout_s=10.0)
    except QueryError as exc:
        assert exc.error.code == "malformed_request"
    else:
        raise AssertionError("an empty replay query must get an ErrorReply")

    again = _replay(zenoh_session, arb.keys, record)
    assert (again.kind, again.approved_plan, again.effective_step) == ("ACK", v1.plan, record.effective_step)
