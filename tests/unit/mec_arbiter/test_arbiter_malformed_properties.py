"""Property test: any mutation of a well-formed request either fails to decode with a message or is decided
(a NACK then names its reasons); nothing raises, and the arbiter goes on deciding well-formed requests."""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from mindcavs_proto import IntentRequest
from mindcavs_proto.codec import DecodeError, decode

from .conftest import arbiter, bsm, plan, request

GOOD = request("V1", plan((2, 11.1111, 2.5), (2, 11.1111, 2.0)), 1, 100.0)
GOOD_JSON = json.loads(GOOD.model_dump_json())

# the values a buggy or hostile client may put anywhere in the document
junk = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.text(max_size=20),
    st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e308, -1e-308, 99.0]),
    st.lists(st.integers(-5, 20), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _paths(doc, prefix=()):
    """Every path to a value in a JSON document (dict keys and list indices)."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


PATHS = [p for p in _paths(GOOD_JSON) if p and p[0] not in ("request_id", "vehicle_id", "run_id")]


def _value_at(doc, path):
    for key in path:
        doc = doc[key]
    return doc


# numbers replaced by other numbers: these mostly decode, so the validator has to give the reason
NUMERIC_PATHS = [p for p in PATHS if type(_value_at(GOOD_JSON, p)) in (int, float)]
bad_numbers = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e9, -1e9, 1e-9]),
                        st.floats(-1e4, 1e4), st.integers(-20, 20))
mutation = st.one_of(
    st.tuples(st.sampled_from(PATHS), junk, st.booleans()),
    st.tuples(st.sampled_from(NUMERIC_PATHS), bad_numbers, st.just(False)),
)


def _mutated(doc, path, value, delete):
    doc = json.loads(json.dumps(doc))
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if delete and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


@settings(max_examples=600, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutation, min_size=1, max_size=3), st.booleans())
def test_a_mutated_request_gets_a_reason_and_the_arbiter_keeps_deciding(mutations, as_bytes_garbage):
    doc = GOOD_JSON
    for path, value, delete in mutations:
        try:
            doc = _mutated(doc, path, value, delete)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed or replaced this path's parent
    raw = json.dumps(doc).encode()  # NaN / Infinity tokens, as a buggy client may send them
    if as_bytes_garbage:
        raw = raw[: len(raw) // 2]  # cut off mid-document
    arb = arbiter(bsms=(bsm("V1", 1, 100.0), bsm("V2", 3, 40.0)))
    try:
        req = decode(IntentRequest, raw)
    except DecodeError as exc:
        event("decode error")
        assert str(exc)  # the error reply carries this message
    else:
        ((decision, _record),) = arb.decide_batch([req], decided_step=0)
        event(decision.kind)
        if decision.kind == "NACK":
            assert decision.rationale and not decision.verdict.ok
    # still deciding: a well-formed request of the same vehicle is approved afterwards
    nxt = GOOD.model_copy(update={"request_id": "next"})
    ((after, _),) = arb.decide_batch([nxt], decided_step=0)
    assert after.kind in ("ACK", "PLAN"), after.rationale
