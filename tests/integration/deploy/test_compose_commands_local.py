"""The containers' command lines run locally: compose.yaml's argv and environment, in its start order.

What compose provides is replaced by local equivalents and nothing else: the `keys` volume by a folder that
keys-init's command line writes (without --owner: every process here is one user), the `zenoh` container by a
router opened from the config it wrote there (users and default-deny access rules) on a loopback port, `postgres`
by a fresh database on the PostgreSQL at 127.0.0.1:5432, and the settings that name where the stack runs
(stackspec.SITE_SETTINGS: endpoint, database URL, API bind address and port, output and state folders, the key
set's files) by local values. Readiness is decided by running each service's compose healthcheck command (which
logs in with the service's own Zenoh user). No container engine is involved.
"""

from __future__ import annotations

import ctypes
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mindcavs_proto import load_scenario

from mindcavs import stackspec

ROOT = Path(__file__).resolve().parents[3]
BIN = Path(sys.executable).parent
PG = "host=127.0.0.1 port=5432 user=postgres dbname=postgres connect_timeout=3"

pytestmark = pytest.mark.postgres


def _load_helper():
    path = ROOT / "tests" / "unit" / "deploy" / "composecheck.py"
    spec = importlib.util.spec_from_file_location("composecheck", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


composecheck = _load_helper()


def _free_port() -> int:
    return stackspec.free_port()


def compose_stack() -> dict[str, stackspec.StackService]:
    """What compose.yaml must run with no variables set, by compose service name."""
    experiment = stackspec.Experiment("S2", load_scenario("S2"), "mind", 1, 0)
    return stackspec.build_stack([experiment], stackspec.COMPOSE_SITE).by_compose_name()


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@pytest.fixture
def fresh_database() -> Iterator[str]:
    """A uniquely named database on the local PostgreSQL (trust auth), dropped afterwards."""
    psycopg = pytest.importorskip("psycopg")
    try:
        admin = psycopg.connect(PG, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL on 127.0.0.1:5432 is unreachable: {' '.join(str(exc).split())}")
    name = f"mindcavs_compose_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


@pytest.fixture
def compose_keys(tmp_path) -> Path:
    """What keys-init writes into the `keys` volume, written by its own command line into a local folder."""
    command = composecheck.load_compose({})["services"]["keys-init"]["command"]
    return composecheck.generated_key_set(command, tmp_path / "keys")


@pytest.fixture
def router_endpoint(compose_keys: Path) -> Iterator[str]:
    """A Zenoh router opened from keys-init's router config, listening on a loopback port instead of 0.0.0.0:7447."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    conf = zenoh.Config.from_file(str(compose_keys / "zenoh-router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    session = zenoh.open(conf)
    try:
        yield endpoint
    finally:
        session.close()


READ_TOKEN = "compose-local-read"  # the token the test gives the audit API in place of compose's API_TOKENS


class LocalCompose:
    """Runs compose.yaml's services of our image as local processes with the same argv and environment."""

    def __init__(self, model: dict, tmp: Path, site: stackspec.Site, keys: Path) -> None:
        self.services = model["services"]
        self.site = site
        self.keys = keys
        self.logs = tmp / "logs"
        self.logs.mkdir()
        self.base_env = {"PATH": os.environ["PATH"], "HOME": str(tmp), "LANG": "C.UTF-8",
                         "MPLCONFIGDIR": str(tmp / "mpl"), "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
        if "PYTHONPATH" in os.environ:  # only when the suite itself runs from a source tree without installing
            self.base_env["PYTHONPATH"] = os.environ["PYTHONPATH"]
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.replaced: dict[str, dict[str, tuple[str, str]]] = {}

    def localize_env(self, name: str) -> dict[str, str]:
        """compose's environment with the site settings swapped for local ones (recorded in `replaced`)."""
        prefix = compose_stack()[name].type.env_prefix
        local = {"zenoh_connect": self.site.endpoint, "database_url": self.site.database_url,
                 "api_host": self.site.api_host, "api_port": self.site.api_port, "out_dir": self.site.out_dir,
                 "state_dir": self.site.state_dir, "api_tokens": f"{READ_TOKEN}:read",
                 "api_open_reads": "false"}  # compose serves no open reads: the test reads with a token
        env = dict(self.services[name]["environment"])
        for key, value in list(env.items()):
            field = key[len(prefix):].lower()
            if value.startswith(f"{stackspec.COMPOSE_KEYS_DIR}/"):
                self.replaced.setdefault(name, {})[key] = (value, self.local_path(value))
                env[key] = self.local_path(value)
            elif field in stackspec.SITE_SETTINGS:
                self.replaced.setdefault(name, {})[key] = (value, local[field])
                env[key] = local[field]
        return env

    def local_path(self, value: str) -> str:
        """A file of the key volume, in the local key set."""
        prefix = f"{stackspec.COMPOSE_KEYS_DIR}/"
        return str(self.keys / value[len(prefix):]) if value.startswith(prefix) else value

    def argv(self, command: list[str]) -> list[str]:
        return [str(BIN / command[0]), *command[1:]]

    def health_argv(self, name: str) -> list[str] | None:
        test = (self.services[name].get("healthcheck") or {}).get("test")
        if not test:
            return None
        assert test[0] == "CMD", test
        return self.argv([self.site.endpoint if a == stackspec.COMPOSE_ENDPOINT else self.local_path(a)
                          for a in test[1:]])

    def start(self, name: str) -> None:
        env = {**self.base_env, **self.localize_env(name)}
        with (self.logs / f"{name}.log").open("ab") as log:
            self.procs[name] = subprocess.Popen(
                self.argv(self.services[name]["command"]), env=env, stdout=log, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with_parent,
            )

    def wait_healthy(self, name: str, timeout_s: float = 90.0) -> None:
        """Run the compose healthcheck until it succeeds (as compose's `service_healthy` does)."""
        argv = self.health_argv(name)
        assert argv, f"{name} has no healthcheck"
        deadline = time.monotonic() + timeout_s
        while True:
            if self.procs[name].poll() is not None:
                pytest.fail(f"{name} exited with {self.procs[name].returncode}:\n{self.tail(name)}")
            if subprocess.run(argv, env=self.base_env, capture_output=True, timeout=30).returncode == 0:
                return
            if time.monotonic() > deadline:
                pytest.fail(f"{name} not healthy within {timeout_s:.0f} s:\n{self.tail(name)}")
            time.sleep(0.5)

    def tail(self, name: str, lines: int = 30) -> str:
        text = (self.logs / f"{name}.log").read_text(errors="replace")
        return "\n".join(text.splitlines()[-lines:])

    def stop_all(self, grace_s: float = 40.0) -> dict[str, int]:
        """SIGTERM every process still running (newest first), then wait; returns the exit codes."""
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes = {}
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait()
        return codes


def start_order(services: dict, provided: set[str]) -> list[list[str]]:
    """Waves of services whose every depends_on target is already up (compose's start order)."""
    pending = {n for n in services if not services[n].get("profiles")} - provided
    done, waves = set(provided), []
    while pending:
        wave = sorted(n for n in pending if set(services[n]["depends_on"]) <= done)
        assert wave, f"depends_on has a cycle or an unknown service among {sorted(pending)}"
        waves.append(wave)
        done |= set(wave)
        pending -= set(wave)
    return waves


def test_compose_command_lines_run_s2_mind_into_results_and_postgres(tmp_path, compose_keys, router_endpoint,
                                                                    fresh_database):
    model = composecheck.load_compose({})
    site = stackspec.Site(endpoint=router_endpoint, out_dir=str(tmp_path / "runs"), database_url=fresh_database,
                          api_host="127.0.0.1", api_port=str(_free_port()), state_dir=str(tmp_path / "arbiter"))
    stack = LocalCompose(model, tmp_path, site, compose_keys)
    waves = start_order(model["services"], provided={"zenoh", "postgres", "keys-init"})
    assert waves[-1] == ["sim-conductor"]
    try:
        for wave in waves:
            for name in wave:
                for dep, cond in model["services"][name]["depends_on"].items():
                    if dep in stack.procs and cond["condition"] == "service_healthy":
                        stack.wait_healthy(dep)
                stack.start(name)
        code = stack.procs["sim-conductor"].wait(timeout=240)
        assert code == 0, stack.tail("sim-conductor")

        results = json.loads((tmp_path / "runs" / "results.json").read_text())
        (run,) = [r for r in results["runs"] if r["run_id"] == "S2-mind-s0"]
        assert run["scenario"] == "S2" and run["mode"] == "mind" and run["completed"], run
        assert (tmp_path / "runs" / "S2-mind-s0" / "telemetry.jsonl").is_file()
        decisions = sum(run["decisions"].values())
        assert decisions >= 1

        import psycopg

        db = fresh_database.rsplit("/", 1)[1]
        deadline, count = time.monotonic() + 20, 0
        with psycopg.connect(f"host=127.0.0.1 port=5432 user=postgres dbname={db}", autocommit=True) as conn:
            while time.monotonic() < deadline:
                count = conn.execute("SELECT count(*) FROM audit_records WHERE run_id = %s",
                                     ("S2-mind-s0",)).fetchone()[0]
                if count >= decisions:
                    break
                time.sleep(0.3)
            assert count == decisions, f"{count} audit records in PostgreSQL for {decisions} decisions"
        asked = urllib.request.Request(f"{site.api_url}/runs", headers={"Authorization": f"Bearer {READ_TOKEN}"})
        with urllib.request.urlopen(asked, timeout=10) as response:
            assert "S2-mind-s0" in response.read().decode()
        assert (tmp_path / "arbiter").is_dir()  # ARBITER_STATE_DIR, a volume under compose
    finally:
        codes = stack.stop_all()
    assert all(p.poll() is not None for p in stack.procs.values())
    assert codes == dict.fromkeys(codes, 0), {n: stack.tail(n, 10) for n, c in codes.items() if c}
    # Only the site settings were changed, and compose had exactly the stack spec's values for them.
    expected = compose_stack()
    for name, changed in stack.replaced.items():
        for key, (compose_value, _local) in changed.items():
            assert expected[name].env[key] == compose_value, (name, key)


def test_viewer_command_serves_the_web_viewer(tmp_path):
    """The `viewer` profile's command line, with its two ports swapped for free ones."""
    model = composecheck.load_compose({})
    command = list(model["services"]["viewer"]["command"])
    web, grpc = _free_port(), _free_port()
    command[command.index("--web-viewer-port") + 1] = str(web)
    command[command.index("--port") + 1] = str(grpc)
    command[command.index("--bind") + 1] = "127.0.0.1"
    proc = subprocess.Popen([str(BIN / command[0]), *command[1:]], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={"PATH": os.environ["PATH"], "HOME": str(tmp_path)},
                            start_new_session=True, preexec_fn=_die_with_parent)
    try:
        deadline, status = time.monotonic() + 30, None
        while time.monotonic() < deadline and status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as response:
                    status = response.status
            except OSError:
                assert proc.poll() is None, "the viewer exited"
                time.sleep(0.3)
        assert status == 200
    finally:
        # `rerun` is a Python wrapper around the viewer binary: signal the whole session it leads.
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        deadline = time.monotonic() + 10
        while _session_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _session_alive(proc.pid), "a viewer process outlived the test"


def _session_alive(sid: int) -> bool:
    """True while any process of session `sid` exists (zombies excluded)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            return True
    return False
