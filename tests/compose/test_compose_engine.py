"""`docker compose up` on a real container engine: S2 in mind mode, the audit API and PostgreSQL, a crash, the viewer.

Runs from `make compose-test`, which starts an engine when none answers and sets MINDCAVS_COMPOSE_FILES (the
offline override on machines without Docker Hub). In a plain `pytest` every test here skips and says why.
The module brings one compose project up once, checks it from the host, and takes it down with `down -v`.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario

from mindcavs.stackspec import free_port

ROOT = Path(__file__).resolve().parents[2]
MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))
COMPOSE_FILES = os.environ.get("MINDCAVS_COMPOSE_FILES", "")
RUN_ID = "S2-mind-s0"
# Fields of a results.json run that say where and how fast it ran, not what happened.
HOST_FIELDS = {"dir", "wall_time_s"}
# A longer health-check timeout than compose.yaml's 10 s, for a machine whose cores other work keeps busy: each
# check is a fresh `mindcavs health` process (~0.7 s of CPU). Unset, the test runs compose.yaml's timing as is.
HEALTH_TIMEOUT = os.environ.get("COMPOSE_TEST_HEALTH_TIMEOUT", "")
BUILD_TIMEOUT_S = 1800  # a cold build installs every wheel; the run itself takes about a minute


def _engine_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "info"], capture_output=True).returncode == 0


def _compose_command() -> list[str] | None:
    """Compose v2 as a docker plugin, else Debian's docker-compose (1.29): both read compose.yaml the same way."""
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    return [shutil.which("docker-compose")] if shutil.which("docker-compose") else None


def _skip_reason() -> str | None:
    if not COMPOSE_FILES:
        return ("needs a container engine and the images' inputs: run `make compose-test` (or set "
                "MINDCAVS_COMPOSE_FILES=compose.yaml where Docker Hub is reachable)")
    if not _engine_answers():
        return "no container engine answers `docker info` (`make compose-test` starts one)"
    if _compose_command() is None:
        return "neither `docker compose` nor `docker-compose` is installed"
    return None


pytestmark = [pytest.mark.compose, pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or "")]


@dataclass
class Stack:
    """One compose project of this module: its command line, environment and host-side folders and ports."""

    argv: list[str]
    env: dict[str, str]
    project: str
    results_dir: Path
    api_port: int
    viewer_port: int
    token: str

    def compose(self, *args: str, timeout_s: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
        proc = subprocess.run([*self.argv, *args], env=self.env, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout_s)
        if check and proc.returncode != 0:
            raise AssertionError(f"{' '.join(args)} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n"
                                 f"{proc.stderr[-3000:]}\n{self.diagnosis()}")
        return proc

    def diagnosis(self) -> str:
        """Each container's state and last health-check output, for a failure message."""
        label = f"label=com.docker.compose.project={self.project}"
        ids = subprocess.run(["docker", "ps", "-aq", "--filter", label], capture_output=True, text=True).stdout.split()
        lines = []
        for cid in ids:
            lines.append(_inspect(cid, "{{.Name}} {{.State.Status}} exit={{.State.ExitCode}} "
                                       "health={{if .State.Health}}{{.State.Health.Status}} {{range .State.Health.Log}}"
                                       "[{{.ExitCode}} {{printf \"%.200s\" .Output}}]{{end}}{{end}}"))
        return "\n".join(lines)

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-q", service).stdout.split()
        assert len(ids) == 1, (service, ids)
        return ids[0]

    def leftovers(self) -> dict[str, list[str]]:
        """Containers, networks and volumes of this project still known to the engine."""
        label = f"label=com.docker.compose.project={self.project}"
        found = {}
        for kind, cmd in (("containers", ["ps", "-aq"]), ("networks", ["network", "ls", "-q"]),
                          ("volumes", ["volume", "ls", "-q"])):
            out = subprocess.run(["docker", *cmd, "--filter", label], capture_output=True, text=True, check=True)
            found[kind] = out.stdout.split()
        return found

    def psql(self, query: str) -> list[list[str]]:
        """Rows of `query` run by psql inside the postgres container (fields split on spaces)."""
        out = self.compose("exec", "-T", "postgres", "psql", "-U", "mindcavs", "-d", "mindcavs", "-tA", "-F", " ",
                           "-c", query).stdout
        return [line.split() for line in out.splitlines() if line.strip()]

    def api(self, path: str, *, token: str | None = None) -> tuple[int, object]:
        request = urllib.request.Request(f"http://127.0.0.1:{self.api_port}{path}")
        if token:
            request.add_header("Authorization", f"Bearer {token}")
        try:
            with urllib.request.urlopen(request, timeout=10) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as err:
            return err.code, json.loads(err.read() or b"null")

    def wait_api(self, timeout_s: float = 120) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.api("/health", token=self.token)[0] == 200:
                    return
            except OSError:
                pass
            assert time.monotonic() < deadline, self.compose("logs", "--tail", "40", "cloud-audit").stdout
            time.sleep(1)


def _read_results(folder: Path) -> dict:
    return json.loads((folder / "results.json").read_text())


def _without_host_fields(run: dict) -> dict:
    return {k: v for k, v in run.items() if k not in HOST_FIELDS}


def _new_stack(tmp: Path, files: list[str], project: str, health_for: tuple[str, ...]) -> Stack:
    """A compose project over `files` (paths from the repository root) plus this test's override: the audit API
    with a token (compose.yaml serves no open reads) and, when asked, the longer health-check timeout."""
    results = tmp / "runs"
    results.mkdir()
    token = secrets.token_hex(16)
    services: dict[str, dict] = {"cloud-audit": {"environment": {"AUDIT_API_TOKENS": f"{token}:read"}}}
    if HEALTH_TIMEOUT:
        for name in health_for:
            services.setdefault(name, {})["healthcheck"] = {"timeout": HEALTH_TIMEOUT}
    override = tmp / "compose.test.yaml"
    override.write_text(json.dumps({"services": services}))
    argv = [*_compose_command(), "-p", project]
    for f in [str(ROOT / f) for f in files] + [str(override)]:
        argv += ["-f", f]
    env = {**os.environ, "SCENARIO": "S2", "MODE": "mind", "RUNS": "1", "SEED": "0", "RESUME": "false",
           "RESULTS_DIR": str(results), "HOST_UID": str(os.getuid()), "HOST_GID": str(os.getgid()),
           "API_PORT": str(free_port()), "VIEWER_PORT": str(free_port()), "VIEWER_GRPC_PORT": str(free_port())}
    return Stack(argv, env, project, results, int(env["API_PORT"]), int(env["VIEWER_PORT"]), token)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """`compose up --build --exit-code-from sim-conductor` for S2 mind seed 0, once; `down -v` at the end."""
    built = _new_stack(tmp_path_factory.mktemp("compose"), COMPOSE_FILES.split(":"), f"mindcavs-test-{os.getpid()}",
                       ("zenoh", "cloud-audit", "mec-arbiter", "vehicle-agent-v1", "vehicle-agent-v2"))
    try:
        started = time.monotonic()
        built.compose("up", "--build", "--exit-code-from", "sim-conductor", timeout_s=BUILD_TIMEOUT_S)
        print(json.dumps({"compose_up_build_and_run_s": round(time.monotonic() - started, 1)}))
        yield built
    finally:
        built.compose("--profile", "viewer", "down", "-v", "--remove-orphans", "--timeout", "40", check=False)


def test_results_and_telemetry_reach_the_host_with_the_launchers_metrics(stack: Stack, tmp_path: Path):
    results = _read_results(stack.results_dir)
    (run,) = results["runs"]
    assert run["run_id"] == RUN_ID and run["completed"] and run["dir"] == f"/runs/{RUN_ID}", run
    telemetry = (stack.results_dir / RUN_ID / "telemetry.jsonl").read_bytes()
    assert telemetry.count(b"\n") == run["steps"]

    local = subprocess.run([MINDCAVS, "run", "--scenario", "S2", "--mode", "mind", "--runs", "1", "--seed", "0",
                            "--out", str(tmp_path / "local"), "--rerun", "off"],
                           capture_output=True, text=True, timeout=600)
    assert local.returncode == 0, local.stdout + local.stderr
    (reference,) = _read_results(tmp_path / "local")["runs"]
    assert _without_host_fields(run) == _without_host_fields(reference)
    assert telemetry == (tmp_path / "local" / RUN_ID / "telemetry.jsonl").read_bytes()
    assert results["summary"] == _read_results(tmp_path / "local")["summary"]


def test_audit_api_answers_runs_with_a_token_and_401_without(stack: Stack):
    # --exit-code-from stopped every container with the conductor; the data is in the volumes.
    stack.compose("up", "-d", "cloud-audit")
    stack.wait_api()
    status, body = stack.api("/runs")
    assert status == 401, body
    status, body = stack.api("/runs", token="not-" + stack.token)
    assert status == 401, body
    status, body = stack.api("/runs", token=stack.token)
    assert status == 200 and RUN_ID in json.dumps(body), body


def test_the_router_speaks_only_tls_to_clients_that_trust_keys_inits_ca(stack: Stack):
    stack.compose("up", "-d", "cloud-audit")
    stack.wait_api()
    login = ["--zenoh-user", "cloud-audit", "--zenoh-password-file", "/keys/participants/cloud-audit.zenoh-password"]

    def health(*args: str) -> subprocess.CompletedProcess[str]:
        return stack.compose("exec", "-T", "cloud-audit", "mindcavs", "health", "cloud-audit", "--instance", "main",
                             *login, *args, check=False, timeout_s=60)

    assert health("--connect", "tls/zenoh:7447", "--tls-root-ca", "/keys/tls/ca.pem").returncode == 0
    plain = health("--connect", "tcp/zenoh:7447")  # the same port without TLS
    assert plain.returncode == 1 and "cannot reach the Zenoh router" in plain.stdout + plain.stderr
    untrusted = health("--connect", "tls/zenoh:7447")  # TLS, but the system's roots do not know keys-init's CA
    assert untrusted.returncode == 1, untrusted.stdout + untrusted.stderr


def test_postgres_holds_exactly_the_runs_decisions_and_verify_is_ok(stack: Stack):
    stack.compose("up", "-d", "cloud-audit")
    stack.wait_api()
    (run,) = _read_results(stack.results_dir)["runs"]
    rows = stack.psql("SELECT run_id, kind, count(*) FROM audit_records GROUP BY run_id, kind")
    stored = {(run_id, kind): int(n) for run_id, kind, n in rows}
    expected = {(RUN_ID, kind): n for kind, n in run["decisions"].items() if n}
    assert sum(expected.values()) >= 1
    assert stored == expected
    status, report = stack.api(f"/runs/{RUN_ID}/verify", token=stack.token)
    assert status == 200 and report["ok"] and report["records"] == sum(expected.values()), report


CRASH_RUNS = 10  # S2 runs take 1-3 s each: enough of them that the crash lands inside the experiment


def test_a_crashed_arbiter_container_is_restarted_and_the_experiment_finishes(stack: Stack, tmp_path: Path):
    """The arbiter's process dies (SIGKILL, as a crash or the OOM killer would) while the conductor runs S2 ten
    times; the restart policy brings it back, no run loses a safe gap, and the conductor ends the experiment with
    status 0. A run after it is decided by the restarted arbiter, and the audit chain goes on across the restart.

    `docker kill` itself is not that crash: the engine marks a killed container as stopped by hand and no
    restart policy applies to it (docs/compose.md), so the process is killed from inside the container.
    """
    again = tmp_path / "runs"
    again.mkdir()
    crash = Stack(stack.argv, {**stack.env, "RESULTS_DIR": str(again), "SEED": "1", "RUNS": str(CRASH_RUNS)},
                  stack.project, again, stack.api_port, stack.viewer_port, stack.token)
    crash.compose("up", "-d", timeout_s=BUILD_TIMEOUT_S)
    conductor, arbiter = crash.container("sim-conductor"), crash.container("mec-arbiter")
    deadline = time.monotonic() + 300
    while crash.psql("SELECT count(*) > 0 FROM audit_records WHERE run_id = 'S2-mind-s1'") != [["t"]]:
        assert time.monotonic() < deadline, crash.compose("logs", "--tail", "40").stdout
        time.sleep(0.5)
    kill = ["python", "-c", "import os; os.kill(int(open('/proc/1/task/1/children').read().split()[0]), 9)"]
    subprocess.run(["docker", "exec", arbiter, *kill], check=True, capture_output=True)
    done_at_kill = len(_read_results(again)["runs"]) if (again / "results.json").exists() else 0
    assert done_at_kill < CRASH_RUNS  # the experiment was still going when its arbiter died
    code = subprocess.run(["docker", "wait", conductor], capture_output=True, text=True, timeout=900, check=True)
    assert code.stdout.strip() == "0", crash.compose("logs", "--tail", "60", "sim-conductor").stdout
    assert _inspect(arbiter, "{{.RestartCount}} {{.State.Running}}") == "1 true"
    runs = _read_results(again)["runs"]
    assert [r["run_id"] for r in runs] == [f"S2-mind-s{seed}" for seed in range(1, CRASH_RUNS + 1)]
    assert all(r["gap_violations"] == 0 for r in runs), runs

    # One more run once the restarted arbiter is healthy: it decides, and the chain verifies across the restart.
    deadline = time.monotonic() + 180
    while _inspect(arbiter, "{{.State.Health.Status}}") != "healthy":
        assert time.monotonic() < deadline, crash.compose("logs", "--tail", "40", "mec-arbiter").stdout
        time.sleep(1)
    after = Stack(stack.argv, {**crash.env, "SEED": "50", "RUNS": "1"}, stack.project, again, stack.api_port,
                  stack.viewer_port, stack.token)
    after.compose("up", "--exit-code-from", "sim-conductor", "sim-conductor", timeout_s=600)
    (last,) = [r for r in _read_results(again)["runs"] if r["run_id"] == "S2-mind-s50"]
    assert last["completed"] and sum(last["decisions"].values()) >= 1, last
    after.compose("up", "-d", "cloud-audit")
    after.wait_api()
    # Every decision a vehicle received has its record. The run the kill lands in may have more: a decision the
    # arbiter made and journaled whose reply died with the process (the vehicle fell back and asked again) is
    # still a decision of the chain. At most one per vehicle of S2 in flight, and only in that one run.
    excess = {}
    for run in [*runs, last]:
        status, report = after.api(f"/runs/{run['run_id']}/verify", token=after.token)
        received = sum(run["decisions"].values())
        assert status == 200 and report["ok"] and report["records"] >= received, (
            json.dumps(report)[:4000], crash.compose("logs", "--tail", "80", "mec-arbiter").stdout[-6000:])
        if report["records"] != received:
            excess[run["run_id"]] = report["records"] - received
    assert len(excess) <= 1 and all(n <= 2 for n in excess.values()), excess


def _inspect(container: str, template: str) -> str:
    return subprocess.run(["docker", "inspect", "-f", template, container], capture_output=True, text=True,
                          check=True).stdout.strip()


def test_viewer_profile_serves_the_web_viewer_over_http(stack: Stack):
    stack.compose("--profile", "viewer", "up", "-d", "viewer")
    deadline, status = time.monotonic() + 60, None
    while status is None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{stack.viewer_port}/", timeout=5) as response:
                status, page = response.status, response.read()
        except OSError:
            assert time.monotonic() < deadline, stack.compose("--profile", "viewer", "logs", "viewer").stdout
            time.sleep(1)
    assert status == 200 and b"<html" in page.lower()


def test_down_removes_every_container_network_and_volume_of_the_project(stack: Stack):
    stack.compose("--profile", "viewer", "down", "-v", "--remove-orphans", "--timeout", "40")
    assert stack.leftovers() == {"containers": [], "networks": [], "volumes": []}


# compose.regions.yaml on top of the files above; `make compose-test` adds its offline override after it.
REGION_FILES = os.environ.get("MINDCAVS_COMPOSE_REGION_FILES", "compose.regions.yaml")
REGIONS_SCENARIO = ROOT / "scenarios" / "two-regions.toml"


def test_two_regions_with_a_router_each_hand_plans_over_tls_and_run_as_the_launcher_does(tmp_path: Path):
    """The two-region example: mec-r1 on the road's router, mec-r2 behind its own (zenoh-r2) linked to it over TLS.
    Both regions decide (a vehicle in both), both chains verify in PostgreSQL, no handover wait ran out, and the
    run is the launcher's `--region-routers` run, byte for byte."""
    run_id = f"{load_scenario(REGIONS_SCENARIO).name}-mind-s0"
    regions = _new_stack(tmp_path, [*COMPOSE_FILES.split(":"), *REGION_FILES.split(":")],
                         f"mindcavs-regions-{os.getpid()}",
                         ("zenoh", "zenoh-r2", "cloud-audit", "mec-arbiter", "mec-arbiter-r2",
                          *(f"vehicle-agent-v{i}" for i in range(1, 7))))
    try:
        regions.compose("up", "--build", "--exit-code-from", "sim-conductor", timeout_s=BUILD_TIMEOUT_S)
        (run,) = _read_results(regions.results_dir)["runs"]
        assert run["run_id"] == run_id and run["failed_agents"] == [], run
        logs = regions.compose("logs", "--no-color", "mec-arbiter", "mec-arbiter-r2").stdout
        assert "no boundary plans" not in logs  # every step's handover set arrived through the link in time
        regions.compose("up", "-d", "cloud-audit")
        regions.wait_api()
        per_mec = {mec: int(n) for mec, n in regions.psql(
            f"SELECT mec_id, count(*) FROM audit_records WHERE run_id = '{run_id}' GROUP BY mec_id")}
        assert set(per_mec) == {"mec-r1", "mec-r2"} and min(per_mec.values()) > 0, per_mec
        crossed = regions.psql(f"SELECT vehicle_id FROM audit_records WHERE run_id = '{run_id}' AND mec_id = 'mec-r1' "
                               f"INTERSECT SELECT vehicle_id FROM audit_records WHERE run_id = '{run_id}' "
                               "AND mec_id = 'mec-r2'")
        assert crossed, "no vehicle was decided in both regions"
        status, report = regions.api(f"/runs/{run_id}/verify", token=regions.token)
        assert status == 200 and report["ok"] and report["records"] == sum(per_mec.values()), report

        local = subprocess.run([MINDCAVS, "run", "--scenario", str(REGIONS_SCENARIO), "--mode", "mind", "--runs", "1",
                                "--seed", "0", "--region-routers", "--out", str(tmp_path / "local"), "--rerun", "off"],
                               capture_output=True, text=True, timeout=600)
        assert local.returncode == 0, local.stdout + local.stderr
        (reference,) = _read_results(tmp_path / "local")["runs"]
        assert _without_host_fields(run) == _without_host_fields(reference)
        assert ((regions.results_dir / run_id / "telemetry.jsonl").read_bytes()
                == (tmp_path / "local" / run_id / "telemetry.jsonl").read_bytes())
    finally:
        regions.compose("down", "-v", "--remove-orphans", "--timeout", "40", check=False)
    assert regions.leftovers() == {"containers": [], "networks": [], "volumes": []}
