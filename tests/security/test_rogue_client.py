"""A rogue process on the router attacking a live run changes nothing: real launcher, real router, real services.

The rogue has no key (and, where the router authenticates, no credentials). It forges an ACK from a queryable
declared "complete", holds every query it gets, forges and replays controls and ticks, forges batch notices
and audit records. Before signed messages each of these steered vehicles or wrote history.
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from mindcavs_proto import BatchDecided, Control, Directive, IntentRequest, Keys, Tick, make_decision
from mindcavs_proto.audit import AuditRecord, SignedAuditRecord
from mindcavs_proto.codec import ENCODING, DecodeError, decode, encode
from mindcavs_proto.intent import Plan, PlanPrimitive, ValidatorVerdict
from mindcavs_proto.security import OPEN, Identity, identity_files, load_identity
from mindcavs_proto.zenoh_access import password_file

from .conftest import e2e_helpers

pytestmark = pytest.mark.e2e

REGION = "local"
STOP_PLAN = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=0.0, hold_s=10.0),))


@dataclass
class Rogue:
    """What the attacker did (the test asserts it attacked, so an unchanged run proves the defence)."""

    forged_acks: int = 0
    held: list = field(default_factory=list, repr=False)  # zenoh queries: their repr raises once dropped
    forged_controls: int = 0
    replayed_controls: int = 0
    forged_ticks: int = 0
    replayed_ticks: int = 0
    forged_notices: int = 0
    forged_records: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


def _attachment(sample: zenoh.Sample) -> bytes | None:
    return sample.attachment.to_bytes() if sample.attachment is not None else None


def _forged_ack(request: IntentRequest) -> object:
    return make_decision(
        kind="ACK", approved_plan=request.plan, request_id=request.request_id, run_id=request.run_id,
        vehicle_id=request.vehicle_id, mec_id="mec-1", decided_step=request.step, effective_step=request.step,
        modelled_latency_s=0.0, rationale="forged", reasoner="rogue", verdict=ValidatorVerdict(ok=True),
    )


def _attack(session: zenoh.Session, rogue: Rogue, insider: Identity = OPEN) -> list:
    """Declare the attacks; with `insider` (a vehicle's key) every forgery carries that vehicle's signature."""
    keys = Keys(REGION)

    def put(key, payload: bytes, kind: str) -> None:
        session.put(key, payload, attachment=insider.seal(kind, payload))

    def on_request_answer(query: zenoh.Query) -> None:
        try:
            request = decode(IntentRequest, query.payload.to_bytes())
            payload = encode(_forged_ack(request))
            query.reply(query.key_expr, payload, encoding=ENCODING, attachment=insider.seal("decision", payload))
            with rogue.lock:
                rogue.forged_acks += 1
        finally:
            query.drop()

    def on_request_hold(query: zenoh.Query) -> None:
        with rogue.lock:
            rogue.held.append(query)  # never answered: the querier's get stays open until its timeout

    seen: set[bytes] = set()  # what the rogue put comes back to its own subscribers

    def on_control(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with rogue.lock:
            if payload in seen:
                return
            seen.add(payload)
        try:
            control = decode(Control, sample.payload.to_bytes())
        except DecodeError:
            return
        if control.vehicle_id == "V2":  # replay it as it was, then forge a crawl in lane 4
            forged = encode(control.model_copy(update={"target_lane": 4, "target_speed_mps": 0.5}))
            with rogue.lock:
                seen.add(forged)
            session.put(sample.key_expr, payload, attachment=_attachment(sample))
            put(sample.key_expr, forged, "control")
            with rogue.lock:
                rogue.replayed_controls += 1
                rogue.forged_controls += 1

    def on_tick(sample: zenoh.Sample) -> None:
        tick = decode(Tick, sample.payload.to_bytes())
        with rogue.lock:
            first = tick.step == 3 and not rogue.replayed_ticks
            rogue.replayed_ticks += int(first)
        if first:
            session.put(sample.key_expr, sample.payload.to_bytes(), attachment=_attachment(sample))
            forged = tick.model_copy(update={"step": 4, "final": True, "bsms": ()})
            put(sample.key_expr, encode(forged), "tick")
            notice = BatchDecided(run_id=tick.run_id, mec_id="mec-1", step=3, directives=(Directive(
                directive_id="rogue-1", run_id=tick.run_id, vehicle_id="V1", caused_by_request_id="rogue",
                caused_by_vehicle_id="V2", approved_plan=STOP_PLAN, decided_step=3, effective_step=5,
                rationale="stop",
            ),))
            put(keys.arbiter_batch_decided(), encode(notice), "directive")
            with rogue.lock:
                rogue.forged_ticks += 1
                rogue.forged_notices += 1

    def on_record(sample: zenoh.Sample) -> None:
        try:
            signed = decode(SignedAuditRecord | AuditRecord, sample.payload.to_bytes())
        except DecodeError:
            return
        record = signed.record if isinstance(signed, SignedAuditRecord) else signed
        if record.rationale.startswith("forged"):
            return
        forged = record.model_copy(update={"rationale": "forged: approved everything"})
        put(sample.key_expr, encode(forged), "audit-record")
        with rogue.lock:
            rogue.forged_records += 1

    return [
        session.declare_queryable(keys.arbiter_request_all(), on_request_answer, complete=True),
        session.declare_queryable(keys.arbiter_request_all(), on_request_hold),
        session.declare_subscriber(keys.control_all(), on_control),
        session.declare_subscriber(keys.tick(), on_tick),
        session.declare_subscriber(keys.audit_all(), on_record),
    ]


def _run_dir(out: Path) -> Path:
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    return Path(run["dir"])


ARGS = ("--scenario", "S2", "--mode", "mind", "--seed", "0", "--rerun", "off")


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean")
    clean = e2e_helpers.run_mindcavs("run", "--out", str(out), *ARGS)
    assert clean.returncode == 0, clean.stdout + clean.stderr
    return out


@pytest.mark.parametrize(
    ("router", "insider"),
    [("secured", False), ("secured", True), ("open", False), ("open", True)],
    ids=["no-login", "V1s-login-and-key", "open-router-no-key", "open-router-V1s-key"],
)
def test_a_rogue_client_attacking_a_live_s2_run_changes_nothing(tmp_path, clean_run, router, insider):
    """Without credentials, and with V1's (its Zenoh login and its key: acting for V2, as the arbiter, as the
    conductor), on the launcher's router with access control and on an open one (`--no-zenoh-access`, as a
    router one does not configure, where only the signatures defend): nothing changes."""
    out = tmp_path / "attacked"
    proc = e2e_helpers.start_mindcavs("run", "--out", str(out), *ARGS,
                                      *(["--no-zenoh-access"] if router == "open" else []))
    seen = e2e_helpers.read_until(proc, "processes:")  # the router listens; the services are starting
    endpoint = re.search(r"Zenoh router (tcp/[\d.]+:\d+)", seen).group(1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    rogue = Rogue()
    identity = OPEN
    (key_set,) = (out / "keys").iterdir()  # made before the router started
    if insider:
        files = identity_files(key_set, "V1")
        identity = load_identity(str(files.key_file), str(files.cert_file), "")
    if insider and router == "secured":  # an open router knows no users (a client offering a login is refused)
        conf.insert_json5("transport/auth/usrpwd/user", '"V1"')
        secret = password_file(key_set, "V1").read_text().strip()
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(secret))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        session = None  # the router refused the client at the door
    try:
        declared = _attack(session, rogue, identity) if session is not None else []
        rest, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, seen + rest
    finally:
        if session is not None:
            for d in declared:
                d.undeclare()
            for query in rogue.held:
                query.drop()
            session.close()
    # without a login the secured router refuses the session; with V1's, or on the open router, it gets on the wire
    assert (session is None) == (router == "secured" and not insider)
    clean_dir, attacked_dir = _run_dir(clean_run), _run_dir(out)
    assert (attacked_dir / "telemetry.jsonl").read_bytes() == (clean_dir / "telemetry.jsonl").read_bytes()
    result = json.loads((out / "results.json").read_text())["runs"][0]
    assert result["decisions"] == json.loads((clean_run / "results.json").read_text())["runs"][0]["decisions"]
    if router == "open":  # everything reached the services: it attacked, so an unchanged run proves the signatures
        assert rogue.forged_acks >= 1 and rogue.held, rogue
        assert rogue.forged_controls >= 1 and rogue.forged_ticks == 1 and rogue.forged_records >= 1, rogue

    from cloud_audit.store import AuditStore
    from mindcavs_proto.security import load_bundle

    store = AuditStore(f"sqlite:///{out / 'audit.sqlite'}", migrate_schema=False)
    try:
        report = store.verify_run(result["run_id"], roots=[load_bundle(key_set / "trust.json").root])
        assert report.ok and report.authenticated == {"mec-1": True}, report
        records = store.records(result["run_id"])
        assert len(records) == sum(result["decisions"].values())
        assert not [r for r in records if "forged" in r.rationale]
        if router == "open":
            assert len(store.quarantined()) >= 1  # the forgeries are kept apart for forensics
    finally:
        store.close()
