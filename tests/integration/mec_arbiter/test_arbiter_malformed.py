"""The arbiter process over a real router: malformed requests get an error reply or a NACK naming the reason,
and the arbiter keeps serving."""

from __future__ import annotations

import json
import threading

import pytest
from mindcavs_proto import Decision, ErrorReply
from mindcavs_proto.bus import publish
from mindcavs_proto.codec import ENCODING, DecodeError, decode


class RawQuery:
    """A `get` with raw bytes, answered in the background (decisions come only after the closing tick)."""

    def __init__(self, session, key: str, payload: bytes, timeout_s: float = 10.0) -> None:
        self.result: tuple[str, object] | None = None
        self._thread = threading.Thread(target=self._run, args=(session, key, payload, timeout_s))
        self._thread.start()

    def _run(self, session, key, payload, timeout_s):
        for reply in session.get(key, payload=payload, encoding=ENCODING, timeout=timeout_s):
            if reply.ok is not None:
                self.result = ("decision", decode(Decision, reply.ok.payload.to_bytes()))
            else:
                raw = reply.err.payload.to_bytes()
                try:
                    self.result = ("error", decode(ErrorReply, raw))
                except DecodeError:
                    self.result = ("error", ErrorReply(code="internal_error", message=raw.decode("utf-8", "replace")))
            return

    def wait(self, timeout_s: float = 15.0):
        self._thread.join(timeout_s)
        assert self.result is not None, "no reply at all"
        return self.result


def _json(request) -> dict:
    return request.model_dump(mode="json")


CASES = {
    "garbage bytes": lambda ok: b"\x00\xff not json \x13",
    # json.dumps writes NaN / Infinity tokens (not strict JSON, but what a buggy client may send)
    "nan speed": lambda ok: json.dumps(
        ok | {"plan": {"primitives": [{"target_lane": 2, "speed_mps": float("nan"), "hold_s": 2.5}]}}
    ).encode(),
    "nan position": lambda ok: json.dumps(ok | {"observation": ok["observation"] | {"x_m": float("nan")}}).encode(),
    "negative hold": lambda ok: json.dumps(
        ok | {"plan": {"primitives": [{"target_lane": 2, "speed_mps": 11.0, "hold_s": -1.0}]}}
    ).encode(),
    "lane out of range": lambda ok: json.dumps(
        ok | {"plan": {"primitives": [{"target_lane": 9, "speed_mps": 11.0, "hold_s": 2.5}]}}
    ).encode(),
    "lane jump": lambda ok: json.dumps(
        ok | {"plan": {"primitives": [{"target_lane": 3, "speed_mps": 11.0, "hold_s": 2.5}]}}
    ).encode(),
    "wrong schema version": lambda ok: json.dumps(ok | {"schema_version": 7}).encode(),
    "oversized": lambda ok: json.dumps(ok | {"request_id": "x" * 70_000}).encode(),
    "too many primitives": lambda ok: json.dumps(
        ok | {"plan": {"primitives": [{"target_lane": 1, "speed_mps": 11.0, "hold_s": 1.0}] * 17}}
    ).encode(),
}
EXPECTED = {  # what the reason must mention (error message or NACK rationale)
    "garbage bytes": "invalid",
    "nan speed": "speed_mps",
    "nan position": "non-finite",
    "negative hold": "hold_s",
    "lane out of range": "outside 1..4",
    "lane jump": "more than one lane",
    "wrong schema version": "schema_version 7",
    "oversized": "exceeds the limit",
    "too many primitives": "primitives",
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_request_gets_error_or_nack_and_the_arbiter_keeps_serving(
    zenoh_session, arbiter_process, wire, spaced_run, case
):
    arb = arbiter_process
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
    good = wire.request(spaced_run, "V1", (2,))
    bad_payload = CASES[case](_json(good.model_copy(update={"request_id": "bad-0"})))
    bad = RawQuery(zenoh_session, arb.keys.arbiter_request("V1"), bad_payload)
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=("bad-0",)))
    kind, answer = bad.wait()
    if kind == "error":
        assert answer.code == "malformed_request" and EXPECTED[case] in answer.message, answer
    else:
        assert answer.kind == "NACK" and EXPECTED[case] in answer.rationale, answer.rationale
        assert not answer.verdict.ok
    # still serving: a well-formed request of the next step is decided
    replies = wire.Replies()
    nxt = wire.request(spaced_run, "V1", (2,), step=1, request_id="good-1")
    replies.send(zenoh_session, arb.keys, nxt)
    publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 2, requests_closed=("good-1",)))
    request_id, decision, error = replies.get()
    assert error is None and request_id == "good-1" and decision.kind in ("ACK", "PLAN")
    assert arb.proc.poll() is None
