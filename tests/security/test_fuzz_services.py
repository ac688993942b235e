"""Hypothesis fuzz of 10,000 inputs against live services: the arbiter, cloud-audit and a conductor's inputs.

`mindcavs serve --no-zenoh-access` runs an open router, cloud-audit and the arbiter as real processes
(signatures on, its own key set) on a store a short run left; a conductor object in this process subscribes to
its inputs on the same router. Each example puts or queries one payload (random bytes, random JSON, or a valid
message with one field replaced) on one of the keys those services read. None of them may die, grow without
bound, store a forged value or stop answering.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import httpx
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mindcavs_proto import Control, Keys, RunInfo, load_scenario
from mindcavs_proto.codec import ENCODING
from mindcavs_proto.security import identity_files, load_identity

from ._attack import rss_mb, status
from .conftest import arbiter_fixtures, e2e_helpers

pytestmark = pytest.mark.e2e

EXAMPLES = 10_000
RSS_GROWTH_LIMIT_MB = 60.0  # a leak of one object per input would show here: 10,000 inputs
KEYS = Keys("local")


def _valid_messages() -> dict[str, dict]:
    """One valid message of each kind the services read, as JSON objects (the seeds of field mutation)."""
    run = RunInfo(run_id="S1-mind-s0", scenario=load_scenario("S1"), mode="mind", seed=0)
    request = arbiter_fixtures.make_request(run, "V1", (2,), step=0, request_id="fuzz-0")
    tick = arbiter_fixtures.make_tick(run, 1, requests_closed=("fuzz-0",))
    control = Control(run_id=run.run_id, vehicle_id="V1", step=1, target_lane=2, target_speed_mps=11.0)
    return {kind: m.model_dump(mode="json") for kind, m in (("request", request), ("tick", tick), ("control", control))}


VALID = _valid_messages()

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False) | st.text(max_size=40),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)

PUT_KEYS = [
    KEYS.tick(), KEYS.control("V1"), KEYS.control("V2"), KEYS.audit("mec-1"), KEYS.audit_checkpoint("mec-1"),
    KEYS.audit_ack("mec-1"), KEYS.manifest("fuzz-run"), KEYS.telemetry("fuzz-run"), KEYS.run_result("fuzz-run"),
    KEYS.arbiter_batch_decided(), KEYS.intent("V1"),
]
QUERY_KEYS = [KEYS.arbiter_request("V1"), KEYS.arbiter_request("V9"), KEYS.arbiter_replay(), KEYS.arbiter_status(),
              KEYS.audit_ack("mec-1")]


def _payloads(valid: dict[str, dict]):
    def mutate(base: dict, field: str, value: object) -> bytes:
        changed = dict(base)
        changed[field] = value
        return json.dumps(changed).encode()

    mutated = st.sampled_from(sorted(valid)).flatmap(
        lambda kind: st.builds(mutate, st.just(valid[kind]), st.sampled_from(sorted(valid[kind])), JSON_VALUES)
    )
    return st.one_of(
        st.binary(max_size=1024),
        JSON_VALUES.map(lambda v: json.dumps(v).encode()),
        mutated,
        st.sampled_from([json.dumps(v).encode() for v in valid.values()]),  # valid but unsigned
    )


PAYLOADS = _payloads(VALID)


def _rss(pids: dict[str, int]) -> dict[str, float]:
    return {name: rss_mb(pid) for name, pid in pids.items()}


def test_ten_thousand_fuzzed_inputs_crash_nothing_store_nothing_and_grow_nothing(tmp_path):
    out = tmp_path / "store"
    first = e2e_helpers.run_mindcavs("run", "--scenario", "S1", "--mode", "mind", "--seed", "0", "--rerun", "off",
                                     "--out", str(out))
    assert first.returncode == 0, first.stdout + first.stderr
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    # An open router: the inputs reach the services (behind the access rules only a participant's own keys would),
    # as from a participant whose login was stolen; the services themselves must withstand them.
    proc = e2e_helpers.start_mindcavs("serve", "--out", str(out), "--token", "fuzz-admin-token", "--no-zenoh-access")
    conductor = session = None
    try:
        seen = e2e_helpers.read_until(proc, "Serving")
        pids = {n: p for n, p in e2e_helpers.parse_pids(seen).items() if n in ("mec-arbiter", "cloud-audit")}
        endpoint = re.search(r"Zenoh router (tcp/[\d.]+:\d+)", seen).group(1)
        api = re.search(r"Audit API: (http://[\d.:]+)", seen).group(1)
        headers = {"Authorization": "Bearer fuzz-admin-token"}
        before_verify = httpx.get(f"{api}/runs/{run['run_id']}/verify", headers=headers, timeout=30).json()
        assert before_verify["ok"], before_verify

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        # a conductor's inputs on the same router, verified with the serve launch's newest key set
        from sim_conductor.node import Conductor

        key_set = max((out / "keys").iterdir())
        files = identity_files(key_set, "sim-conductor")
        conductor = Conductor(session, KEYS, control_timeout_s=1.0, start_timeout_s=1.0, status_timeout_s=1.0,
                              identity=load_identity(str(files.key_file), str(files.cert_file),
                                                     str(files.trust_bundle)))
        status(session, KEYS)  # the arbiter answers before the fuzz
        rss_before = _rss(pids)
        sent = {"put": 0, "query": 0}

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def fuzz(data):
            payload = data.draw(PAYLOADS)
            if data.draw(st.booleans()):
                session.put(data.draw(st.sampled_from(PUT_KEYS)), payload, encoding=ENCODING)
                sent["put"] += 1
            else:
                session.get(data.draw(st.sampled_from(QUERY_KEYS)), lambda _reply: None, payload=payload,
                            encoding=ENCODING, timeout=0.5)
                sent["query"] += 1

        fuzz()
        assert sent["put"] + sent["query"] == EXAMPLES, sent
        time.sleep(3.0)  # let the services drain what was sent

        assert proc.poll() is None, "the launcher stopped"
        for name, pid in pids.items():
            assert e2e_helpers.alive(pid), f"{name} died under the fuzz"
        growth = {name: mb - rss_before[name] for name, mb in _rss(pids).items()}
        assert all(g < RSS_GROWTH_LIMIT_MB for g in growth.values()), (rss_before, growth)
        assert status(session, KEYS).mec_id == "mec-1"  # still answering
        health = httpx.get(f"{api}/health", headers=headers, timeout=30)
        assert health.status_code == 200, health.text
        after_verify = httpx.get(f"{api}/runs/{run['run_id']}/verify", headers=headers, timeout=30).json()
        assert after_verify["ok"] and after_verify["records"] == before_verify["records"], after_verify
        runs = httpx.get(f"{api}/runs", headers=headers, timeout=30).json()
        assert "fuzz-run" not in json.dumps(runs)  # no forged manifest, result or frame was stored
        assert sum(conductor.signature_refusals().values()) > 0  # the conductor saw and refused inputs
    finally:
        if conductor is not None:
            conductor.close()
        if session is not None:
            session.close()
        proc.terminate()
        proc.communicate(timeout=60)
    assert "Traceback" not in (Path(out) / "logs" / "mec-arbiter.log").read_text()
    assert "Traceback" not in (Path(out) / "logs" / "cloud-audit.log").read_text()
