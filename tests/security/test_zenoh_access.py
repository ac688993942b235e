"""The router of a key set lets in only its users and forwards only what each participant's role may send.

A real `python -m mindcavs.router --config zenoh-router.json5` process and real client sessions. Every attack is
run twice: against the secured router (refused) and against an open router (delivered), so each test shows that
what it checks is the router's doing, not a quiet wire.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from mindcavs_proto import Keys
from mindcavs_proto.bus import open_session
from mindcavs_proto.settings import ZenohSettings, load_settings
from mindcavs_proto.zenoh_access import OPERATOR_ID, ZENOH_ROUTER_CONFIG, password_file

from mindcavs.keyset import issue_key_set, participants

REGION = "local"
KEYS = Keys(REGION)
DELIVERY_WAIT_S = 3.0  # a put that is allowed arrives well within this on loopback
AFTER_ALLOWED_S = 0.3  # once a later allowed message arrived, an earlier denied one would have too


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"router did not listen on port {port}")


@dataclass(frozen=True)
class Router:
    endpoint: str
    keys_dir: Path | None  # None: the open router of today's `--no-security`

    def settings(self, subject: str | None) -> ZenohSettings:
        """Client settings logged in as `subject` (its password from the key set); anonymous on an open router."""
        if subject is None or self.keys_dir is None:
            return ZenohSettings(zenoh_connect=self.endpoint, region=REGION)
        return ZenohSettings(zenoh_connect=self.endpoint, region=REGION, zenoh_username=subject,
                             zenoh_password_file=str(password_file(self.keys_dir, subject)))

    def session(self, subject: str | None) -> zenoh.Session:
        return open_session(self.settings(subject))


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("keys")
    issue_key_set(folder, participants([("V1", False), ("V2", False)]), region=REGION)
    return folder


def _start_router(keys_dir: Path | None) -> Iterator[Router]:
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = [sys.executable, "-m", "mindcavs.router", "--listen", endpoint]
    if keys_dir is not None:
        argv += ["--config", str(keys_dir / ZENOH_ROUTER_CONFIG)]
    proc = subprocess.Popen(argv, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        _wait_for_port(port)
        yield Router(endpoint, keys_dir)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture(scope="module")
def secured(keys_dir: Path) -> Iterator[Router]:
    yield from _start_router(keys_dir)


@pytest.fixture(scope="module")
def open_router() -> Iterator[Router]:
    yield from _start_router(None)


@pytest.fixture(params=["secured", "open"])
def router(request) -> Router:
    """Both routers: the test asserts refusal on the secured one and delivery on the open one."""
    return request.getfixturevalue("secured" if request.param == "secured" else "open_router")


class Inbox:
    """Payloads a subscriber received, with a wait for a given one."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait_for(self, payload: bytes, timeout_s: float = DELIVERY_WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while payload not in self.payloads:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    @property
    def payloads(self) -> list[bytes]:
        return [p for _, p in self.items]


def _put_after_subscribed(publisher: zenoh.Session, key: str, payload: bytes) -> None:
    """A put once the router has told the publisher of the subscriber (a client sends only to known ones)."""
    time.sleep(0.3)
    publisher.put(key, payload)


def _denied_then_allowed(
    router: Router, subscriber: str, sub_key: str, attacker: str, attack_key: str, legit: str, legit_key: str,
) -> Inbox:
    """`attacker` puts on `attack_key`, then `legit` on `legit_key`; what `subscriber` on `sub_key` received."""
    inbox = Inbox()
    with router.session(subscriber) as sub_s, router.session(attacker) as bad_s, router.session(legit) as ok_s:
        sub = sub_s.declare_subscriber(sub_key, inbox)
        _put_after_subscribed(bad_s, attack_key, b"forged")
        ok_s.put(legit_key, b"genuine")
        assert inbox.wait_for(b"genuine"), f"{legit}'s own message on {legit_key} was not delivered"
        time.sleep(AFTER_ALLOWED_S)
        sub.undeclare()
    return inbox


def _refused_on_secured(router: Router, inbox: Inbox) -> None:
    if router.keys_dir is not None:
        assert b"forged" not in inbox.payloads, inbox.items
    else:  # the same attack works on an open router: what the secured one refuses is real
        assert b"forged" in inbox.payloads, inbox.items


def test_a_session_without_the_password_cannot_connect(secured, keys_dir, tmp_path):
    with pytest.raises(zenoh.ZError):
        open_session(secured.settings(None))
    wrong = tmp_path / "wrong-password"
    wrong.write_text("not-the-password\n", encoding="utf-8")
    with pytest.raises(zenoh.ZError):
        open_session(ZenohSettings(zenoh_connect=secured.endpoint, zenoh_username="V1",
                                   zenoh_password_file=str(wrong)))
    with secured.session("V1"):  # the right password does
        pass


def test_the_open_router_lets_anyone_in(open_router):
    with open_router.session(None):
        pass


def test_a_vehicle_cannot_put_another_vehicles_control(router):
    """V1 forges V2's control; the conductor (subscribed to every control) never sees it, but V1's own."""
    inbox = _denied_then_allowed(router, "sim-conductor", KEYS.control_all(),
                                 "V1", KEYS.control("V2"), "V1", KEYS.control("V1"))
    _refused_on_secured(router, inbox)
    assert (KEYS.control("V1"), b"genuine") in inbox.items


def test_a_vehicle_cannot_put_ticks(router):
    inbox = _denied_then_allowed(router, "V2", KEYS.tick(), "V1", KEYS.tick(), "sim-conductor", KEYS.tick())
    _refused_on_secured(router, inbox)


def test_a_vehicle_cannot_put_audit_records(router):
    inbox = _denied_then_allowed(router, "cloud-audit", KEYS.audit_all(),
                                 "V1", KEYS.audit("mec-1"), "mec-1", KEYS.audit("mec-1"))
    _refused_on_secured(router, inbox)


def test_a_vehicle_cannot_subscribe_to_other_vehicles_controls(router):
    """Reading: V1's subscription on every control gets nothing (no declare_subscriber right on it)."""
    inbox = Inbox()
    with router.session("V1") as v1, router.session("V2") as v2, router.session("sim-conductor") as conductor:
        watch = Inbox()
        conductor.declare_subscriber(KEYS.control_all(), watch)
        v1.declare_subscriber(KEYS.control_all(), inbox)
        _put_after_subscribed(v2, KEYS.control("V2"), b"forged")  # "forged" = what V1 must not see
        assert watch.wait_for(b"forged")
        time.sleep(AFTER_ALLOWED_S)
    _refused_on_secured(router, inbox)


def _ask(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=1.0) if r.ok is not None]


def test_a_vehicle_cannot_serve_arbiter_requests(router):
    """V1 declares the arbiter's request queryable: V2's request never reaches it; the MEC's queryable answers."""
    asked: list[str] = []

    def fake_arbiter(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"forged")

    with router.session("V1") as v1, router.session("V2") as v2:
        fake = v1.declare_queryable(KEYS.arbiter_request_all(), fake_arbiter)
        time.sleep(0.3)
        answers = _ask(v2, KEYS.arbiter_request("V2"))
        fake.undeclare()
        with router.session("mec-1") as mec:
            mec.declare_queryable(KEYS.arbiter_request_all(), lambda q: q.reply(q.key_expr, b"genuine"))
            time.sleep(0.3)
            assert _ask(v2, KEYS.arbiter_request("V2")) == [b"genuine"]
    if router.keys_dir is not None:
        assert answers == [] and asked == []
    else:
        assert answers == [b"forged"] and asked == [KEYS.arbiter_request("V2")]


def test_a_vehicle_cannot_query_for_another_vehicle(router):
    """V1 asks the arbiter in V2's name: the query does not reach the arbiter."""
    asked: list[str] = []

    def arbiter(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"decision")

    with router.session("mec-1") as mec, router.session("V1") as v1:
        mec.declare_queryable(KEYS.arbiter_request_all(), arbiter)
        time.sleep(0.3)
        forged = _ask(v1, KEYS.arbiter_request("V2"))
        assert _ask(v1, KEYS.arbiter_request("V1")) == [b"decision"]
    if router.keys_dir is not None:
        assert forged == [] and asked == [KEYS.arbiter_request("V1")]
    else:
        assert forged == [b"decision"]


def test_liveliness_tokens_only_for_ones_own_service_key(router):
    with router.session("V1") as v1, router.session(OPERATOR_ID) as operator:
        own = v1.liveliness().declare_token(KEYS.alive("vehicle-agent", "V1"))
        fake = v1.liveliness().declare_token(KEYS.alive("mec-arbiter", "mec-1"))
        time.sleep(0.5)
        seen = {str(r.ok.key_expr) for r in operator.liveliness().get(KEYS.alive_all(), timeout=1.0) if r.ok}
        own.undeclare()
        fake.undeclare()
    assert KEYS.alive("vehicle-agent", "V1") in seen
    assert (KEYS.alive("mec-arbiter", "mec-1") in seen) is (router.keys_dir is None), seen


def test_an_unreadable_password_file_exits_2_naming_the_setting(tmp_path, monkeypatch, capsys):
    class AgentLike(ZenohSettings):
        model_config = {"env_prefix": "ACLTEST_"}

    monkeypatch.setenv("ACLTEST_ZENOH_USERNAME", "V1")
    monkeypatch.setenv("ACLTEST_ZENOH_PASSWORD_FILE", str(tmp_path / "missing"))
    with pytest.raises(SystemExit) as exc:
        load_settings(AgentLike, "vehicle-agent")
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ACLTEST_ZENOH_PASSWORD_FILE" in err and "missing" in err


def test_a_user_without_its_password_file_is_a_bad_setting(monkeypatch):
    with pytest.raises(ValueError, match="go together"):
        ZenohSettings(zenoh_username="V1")


def test_password_files_are_private(keys_dir):
    for subject in ("V1", "mec-1", "sim-conductor", "cloud-audit", "rerun-bridge", OPERATOR_ID):
        mode = password_file(keys_dir, subject).stat().st_mode & 0o777
        assert mode == 0o600, (subject, oct(mode))
    assert (keys_dir / "zenoh-users.txt").stat().st_mode & 0o777 == 0o600


def _health(router: Router, *extra: str) -> subprocess.CompletedProcess:
    code = "from mindcavs.cli import app; app()"
    return subprocess.run([sys.executable, "-c", code, "health", "vehicle-agent", "--instance", "V1",
                           "--connect", router.endpoint, *extra], capture_output=True, text=True, timeout=60)


def test_health_logs_in_with_the_operator_user(secured, keys_dir):
    with secured.session("V1") as v1:
        token = v1.liveliness().declare_token(KEYS.alive("vehicle-agent", "V1"))
        time.sleep(0.3)
        anonymous = _health(secured)
        operator = _health(secured, "--zenoh-user", OPERATOR_ID,
                           "--zenoh-password-file", str(password_file(keys_dir, OPERATOR_ID)))
        token.undeclare()
    assert anonymous.returncode == 1, anonymous.stdout + anonymous.stderr
    assert operator.returncode == 0, operator.stdout + operator.stderr




def test_keys_init_writes_a_router_config_zenohd_reads(tmp_path):
    """The generated config is a router config Zenoh parses; with --router-rest it also serves compose's check."""
    import json

    from typer.testing import CliRunner

    from mindcavs.cli import app

    folder = tmp_path / "keys"
    result = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", "S2", "--region", "east",
                                      "--router-rest", "127.0.0.1:8000"])
    assert result.exit_code == 0, result.output
    conf = zenoh.Config.from_file(str(folder / ZENOH_ROUTER_CONFIG))
    get = lambda path: json.loads(conf.get_json(path))  # noqa: E731
    assert get("mode") == "router" and get("scouting/multicast/enabled") is False
    assert get("listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get("transport/auth/usrpwd/dictionary_file") == str((folder / "zenoh-users.txt").resolve())
    assert get("access_control/enabled") is True and get("access_control/default_permission") == "deny"
    assert get("plugins/rest/http_port") == "127.0.0.1:8000"
    users = dict(line.split(":", 1) for line in (folder / "zenoh-users.txt").read_text().splitlines())
    assert set(users) == {"V1", "V2", "mec-1", "sim-conductor", "cloud-audit", "rerun-bridge", OPERATOR_ID}
    assert users["V1"] == password_file(folder, "V1").read_text().strip()
    rules = get("access_control/rules")
    assert all(k.startswith("mindcavs/@v1/east/") for r in rules for k in r["key_exprs"])
    bad = CliRunner().invoke(app, ["keys", "init", str(tmp_path / "k2"), "--region", "a/b"])
    assert bad.exit_code == 2 and "region" in bad.output


def test_the_launcher_passes_every_service_its_login_and_the_router_its_config(tmp_path):
    from mindcavs_proto import load_scenario

    from mindcavs import launcher

    experiments = [launcher.Experiment("S2", load_scenario("S2"), "mind", 1, 0)]
    plan = launcher.plan_launch(experiments, tmp_path, rerun="save")
    router, *services = plan.services
    config = Path(router.argv[router.argv.index("--config") + 1])
    assert config.is_file() and config.name == ZENOH_ROUTER_CONFIG
    for spec in (*services, *plan.conductors):
        (user_key,) = [k for k in spec.env if k.endswith("_ZENOH_USERNAME")]
        prefix = user_key[: -len("ZENOH_USERNAME")]
        assert Path(spec.env[f"{prefix}ZENOH_PASSWORD_FILE"]) == password_file(config.parent, spec.env[user_key])
        assert Path(spec.env[f"{prefix}ZENOH_PASSWORD_FILE"]).is_file(), spec.name
    assert plan.operator is not None and Path(plan.operator.password_file).is_file()
    open_plan = launcher.plan_launch(experiments, tmp_path / "open", security=False)
    assert "--config" not in open_plan.services[0].argv and open_plan.operator is None
    assert not any("ZENOH_USERNAME" in k for s in open_plan.services for k in s.env)


def test_keys_init_reuse_keeps_a_complete_set_and_refuses_one_that_lacks_a_vehicle(tmp_path):
    """compose's keys-init runs on every `up`: the first writes, later ones keep (logins stay valid)."""
    from typer.testing import CliRunner

    from mindcavs.cli import app

    folder = tmp_path / "keys"
    first = CliRunner().invoke(app, ["keys", "init", str(folder), "--reuse", "--scenario", "S2"])
    assert first.exit_code == 0, first.output
    before = password_file(folder, "V1").read_text()
    again = CliRunner().invoke(app, ["keys", "init", str(folder), "--reuse", "--scenario", "S2"])
    assert again.exit_code == 0 and "kept" in again.output
    assert password_file(folder, "V1").read_text() == before
    more = CliRunner().invoke(app, ["keys", "init", str(folder), "--reuse", "--vehicles", "V7"])
    assert more.exit_code == 2 and "V7" in more.output and "--force" in more.output
    bad_owner = CliRunner().invoke(app, ["keys", "init", str(folder), "--reuse", "--owner", "V1=me"])
    assert bad_owner.exit_code == 2 and "ID=UID:GID" in bad_owner.output


@pytest.mark.skipif(os.geteuid() != 0, reason="chown needs root (compose's keys-init runs as root)")
def test_keys_init_gives_each_participants_files_to_its_user(tmp_path):
    from typer.testing import CliRunner

    from mindcavs.cli import app

    folder = tmp_path / "keys"
    result = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", "S2", "--owner", "*=1000:1000",
                                      "--owner", "sim-conductor=1234:1234"])
    assert result.exit_code == 0, result.output
    assert password_file(folder, "V1").stat().st_uid == 1000
    assert (folder / "zenoh-users.txt").stat().st_uid == 1000
    conductor = password_file(folder, "sim-conductor").stat()
    assert (conductor.st_uid, conductor.st_gid, conductor.st_mode & 0o777) == (1234, 1234, 0o600)


def test_tls_router_with_logins_and_access_control(tmp_path):
    """`keys init --tls-host`: the router listens on tls/, a client that trusts the key set's CA and logs in is
    served (and still only within its rights); one without the CA cannot connect."""
    from mindcavs_proto.zenoh_access import tls_files

    folder = tmp_path / "keys"
    issue_key_set(folder, participants([("V1", False), ("V2", False)]), tls_hostnames=["localhost"])
    port = _free_port()
    endpoint = f"tls/localhost:{port}"
    argv = [sys.executable, "-m", "mindcavs.router", "--listen", endpoint,
            "--config", str(folder / ZENOH_ROUTER_CONFIG)]
    proc = subprocess.Popen(argv, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ca = str(tls_files(folder).ca_file)

    def login(subject: str, ca_file: str = ca) -> ZenohSettings:
        return ZenohSettings(zenoh_connect=endpoint, zenoh_username=subject, zenoh_tls_root_ca_file=ca_file,
                             zenoh_password_file=str(password_file(folder, subject)))

    try:
        _wait_for_port(port)
        inbox = Inbox()
        with open_session(login("sim-conductor")) as conductor, open_session(login("V1")) as v1:
            conductor.declare_subscriber(KEYS.control_all(), inbox)
            _put_after_subscribed(v1, KEYS.control("V2"), b"forged")
            v1.put(KEYS.control("V1"), b"genuine")
            assert inbox.wait_for(b"genuine")
            time.sleep(AFTER_ALLOWED_S)
        assert b"forged" not in inbox.payloads
        other_ca = tmp_path / "other"
        from mindcavs_proto.zenoh_access import issue_router_tls

        with pytest.raises(zenoh.ZError):  # a router certificate from another CA is not trusted
            open_session(login("V1", str(issue_router_tls(other_ca, ["localhost"]).ca_file)))
        with pytest.raises(zenoh.ZError):  # nor plain TCP on a TLS port
            open_session(ZenohSettings(zenoh_connect=f"tcp/127.0.0.1:{port}", zenoh_username="V1",
                                       zenoh_password_file=str(password_file(folder, "V1"))))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert tls_files(folder).key_file.stat().st_mode & 0o777 == 0o600


def test_an_unreadable_tls_ca_file_is_a_bad_setting(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        ZenohSettings(zenoh_tls_root_ca_file=str(tmp_path / "missing.pem"))
