"""Proto Zenoh glue over a real router: typed pub/sub, query/reply, error replies, liveliness."""

from __future__ import annotations

import threading
import time

import pytest
from mindcavs_proto import Control, Keys, decode
from mindcavs_proto.bus import (
    QueryError,
    alive_instances,
    declare_liveliness,
    open_session,
    publish,
    query,
    query_async,
    reply,
    reply_error,
    subscribe,
)


def _wait_for(predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _control(step=0):
    return Control(run_id="r", vehicle_id="V1", step=step, target_lane=2, target_speed_mps=11.0)


def test_typed_publish_subscribe_between_two_sessions(zenoh_settings, zenoh_session):
    keys = Keys(zenoh_settings.region)
    received = []
    with open_session(zenoh_settings) as other:
        subscribe(other, keys.control_all(), Control, lambda msg, key: received.append((msg, key)))
        time.sleep(0.2)
        publish(zenoh_session, keys.control("V1"), _control())
        zenoh_session.put(keys.control("V1"), b"{garbage")  # dropped, the subscriber keeps working
        publish(zenoh_session, keys.control("V1"), _control(1))
        assert _wait_for(lambda: len(received) == 2)
    assert [m.step for m, _ in received] == [0, 1] and received[0][1] == keys.control("V1")


def test_query_reply_and_error_reply(zenoh_settings, zenoh_session):
    keys = Keys(zenoh_settings.region)

    def serve(q):
        msg = decode(Control, q.payload.to_bytes())
        if msg.step < 0 or msg.target_lane > 3:
            reply_error(q, "malformed_request", "lane too high")
        else:
            reply(q, msg.model_copy(update={"step": msg.step + 1}))

    with open_session(zenoh_settings) as server:
        server.declare_queryable(keys.arbiter_request_all(), serve)
        time.sleep(0.2)
        answer = query(zenoh_session, keys.arbiter_request("V1"), _control(4), Control, timeout_s=2.0)
        assert answer.step == 5
        with pytest.raises(QueryError, match="lane too high"):
            query(zenoh_session, keys.arbiter_request("V1"), _control().model_copy(update={"target_lane": 4}),
                  Control, timeout_s=2.0)
        done = threading.Event()
        got = []
        query_async(zenoh_session, keys.arbiter_request("V1"), _control(7), Control, 2.0,
                    lambda m, e: (got.append((m, e)), done.set()))
        assert done.wait(3.0) and got[0][0].step == 8 and got[0][1] is None


def test_query_without_queryable_returns_none_after_timeout(zenoh_settings, zenoh_session):
    assert query(zenoh_session, Keys(zenoh_settings.region).arbiter_request("V9"), _control(), Control, 0.3) is None


def test_liveliness_appears_and_disappears(zenoh_settings, zenoh_session):
    keys = Keys(zenoh_settings.region)
    with open_session(zenoh_settings) as other:
        token = declare_liveliness(other, keys.alive("vehicle-agent", "V1"))
        assert _wait_for(lambda: alive_instances(zenoh_session, keys.alive_all("vehicle-agent"))
                         == {keys.alive("vehicle-agent", "V1")})
        token.undeclare()
        assert _wait_for(lambda: not alive_instances(zenoh_session, keys.alive_all("vehicle-agent")))
