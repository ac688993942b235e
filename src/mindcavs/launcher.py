"""Local launcher: router + cloud-audit + mec-arbiter + vehicle agents + conductor, as OS processes.

Vehicle agents: one process per connected vehicle for small fleets, several vehicles per process for large ones
(`stackspec.default_vehicles_per_process`, or `mindcavs run --vehicles-per-process N`).

It composes the services through processes and the Zenoh wire only; it never imports a service.
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mindcavs_proto import Keys, bus
from mindcavs_proto.settings import ZenohSettings
from mindcavs_proto.zenoh_access import OPERATOR_ID, password_file, region_router_config_name
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from .keyset import earlier_roots, fresh_key_set, missing_identities, missing_zenoh_access
from .stackspec import (  # noqa: F401 (re-exported)
    DEFAULT_LATENCY_PROFILE,
    LATENCY_PROFILES,
    SERVICE_PREFIXES,
    Experiment,
    agent_vehicle_ids,
    build_stack,
    default_vehicles_per_process,
    free_port,
    identity_subjects,
    local_site,
    mec_ids,
    mec_regions,
)
from .supervisor import ServiceSpec, Supervisor

log = logging.getLogger("mindcavs")
BUILT_MODES = ("ia", "fcfs", "marl", "mind")
BRIDGE_STOP_GRACE_S = 20.0  # > the bridge's own drain bound (rerun_bridge.node.STOP_DRAIN_MAX_S)


class LaunchError(RuntimeError):
    """The stack could not start or a run could not go on; the message names the service."""


@dataclass(frozen=True)
class ZenohLogin:
    """A usrpwd user and the file with its password."""

    username: str
    password_file: str


@dataclass(frozen=True)
class LaunchPlan:
    """Everything the launcher starts, with the settings each process gets (env), before anything runs."""

    endpoint: str
    api_url: str
    api_token: str  # admin token of this launch's audit API ("" = none set)
    region: str
    services: tuple[ServiceSpec, ...]
    conductors: tuple[ServiceSpec, ...]  # run one after another, one per experiment
    waits_for: tuple[tuple[str, str], ...]  # (service, instance) liveliness tokens to wait for
    operator: ZenohLogin | None = None  # the launcher's own login to a router with access control
    agent_processes: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (process name, the vehicles it drives)
    vehicles_per_process: int = 1

    def operator_settings(self) -> ZenohSettings:
        """The launcher's own Zenoh session: it only reads liveliness (the operator user's one right)."""
        login = {"zenoh_username": self.operator.username, "zenoh_password_file": self.operator.password_file} \
            if self.operator else {}
        return ZenohSettings(zenoh_connect=self.endpoint, **login)



def plan_launch(
    experiments: list[Experiment], out_dir: Path, *, region: str = "local", router_port: int | None = None,
    api_port: int | None = None, database_url: str | None = None, resume: bool = False, rerun: str = "off",
    api_token: str = "", read_token: str = "", latency_profile: str = DEFAULT_LATENCY_PROFILE, fault: str = "",
    keys: Path | None = None, security: bool = True, zenoh_access: bool = True,
    vehicles_per_process: int | None = None, region_routers: bool = False,
) -> LaunchPlan:
    """Decide the processes and their environment from the stack spec that compose.yaml follows too.

    `rerun` other than "off" adds the Rerun bridge (a local observer on the wire, not part of the stack
    compose runs): save | spawn | connect=HOST:PORT. `latency_profile` is the arbiter's modelled latency profile.
    With `security` (the default) every participant gets its key and certificate: from `keys` (a `mindcavs
    keys init` folder) or from a fresh key set made for this launch under `<out>/keys/`. `vehicles_per_process`
    None chooses from the fleet size and the CPUs (`default_vehicles_per_process`). `region_routers` gives every
    MEC region after the first its own Zenoh router, linked to the road's, which its arbiter connects to.
    """
    tokens = [f"{api_token}:admin"] * bool(api_token) + [f"{read_token}:read"] * bool(read_token)
    keys_dir: Path | None = None
    roots: list[Path] = []
    if security:
        try:
            subjects = identity_subjects(experiments, rerun)
        except ValueError as exc:
            raise LaunchError(str(exc)) from None
        if keys is not None:
            missing = missing_identities(keys, subjects)
            if missing:
                raise LaunchError(f"--keys {keys}: no key or certificate for {', '.join(missing)} "
                                  "(make them with `mindcavs keys init`)")
            missing = missing_zenoh_access(keys, [*subjects, OPERATOR_ID])
            routers = [name for name in (region_router_config_name(r) for r in mec_regions(experiments)[1:])
                       if not (keys / name).is_file()] if region_routers and zenoh_access else []
            if routers and not missing:
                raise LaunchError(f"--keys {keys}: no {', '.join(routers)} (make the key set with `mindcavs keys "
                                  "init --scenario ... --region-routers`)")
            if missing:
                raise LaunchError(f"--keys {keys}: no {', '.join(missing)} (a key set of `mindcavs keys init` "
                                  "from before Zenoh access control; make a new one)")
            keys_dir = keys
        else:
            keys_dir = fresh_key_set(out_dir, [e.scenario for e in experiments], mec_ids(experiments),
                                     region=region, mec_regions=mec_regions(experiments),
                                     region_routers=region_routers)
        roots = earlier_roots(out_dir, keys_dir)
    site = local_site(out_dir, router_port=router_port, api_port=api_port, database_url=database_url,
                      api_tokens=",".join(tokens), keys_dir=keys_dir, trusted_roots=roots, zenoh_access=zenoh_access)
    try:
        if vehicles_per_process is None:
            vehicles_per_process = default_vehicles_per_process(len(agent_vehicle_ids(experiments)))
        stack = build_stack(experiments, site, region=region, resume=resume, rerun=rerun,
                            latency_profile=latency_profile, fault=fault, vehicles_per_process=vehicles_per_process,
                            region_routers=region_routers)
    except ValueError as exc:  # experiments that cannot share one launch, a bad vehicles-per-process
        raise LaunchError(str(exc)) from None
    services, waits = stack.process_specs(), stack.waits_for
    operator = ZenohLogin(OPERATOR_ID, str(password_file(keys_dir.resolve(), OPERATOR_ID))) if site.logins else None
    agents = tuple((s.name, s.hosts) for s in stack.services if s.hosts)
    return LaunchPlan(site.endpoint, site.api_url, api_token, stack.region, services, stack.conductor_specs(), waits,
                      operator, agents, vehicles_per_process)


def _wait_for_port(endpoint: str, timeout_s: float) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def _raise_if_dead(sup: Supervisor, console: Console) -> None:
    dead = sup.poll(on_event=lambda m: console.print(f"[yellow]{m}[/]"))
    for name, code in dead.items():
        raise LaunchError(f"{name} exited with code {code} during start-up:\n{sup.log_tail(name)}")


@contextmanager
def started_stack(
    plan: LaunchPlan, out_dir: Path, console: Console, *, start_timeout_s: float = 60.0,
) -> Iterator[Supervisor]:
    """Start the router and every long-running service, wait for their liveliness; stop them all on exit."""
    with Supervisor(out_dir / "logs") as sup:
        router, *others = plan.services
        sup.start(router)
        if not _wait_for_port(plan.endpoint, 10.0):
            _raise_if_dead(sup, console)
            raise LaunchError(f"router did not listen on {plan.endpoint} within 10 s")
        # region routers next, each listening before its arbiter connects
        for spec in [s for s in others if s.name.startswith("router-")]:
            sup.start(spec)
            listen = spec.argv[spec.argv.index("--listen") + 1]
            if not _wait_for_port(listen, 10.0):
                _raise_if_dead(sup, console)
                raise LaunchError(f"{spec.name} did not listen on {listen} within 10 s")
        others = [s for s in others if not s.name.startswith("router-")]
        keys = Keys(plan.region)
        with bus.open_session(plan.operator_settings()) as session:
            for spec in others:
                sup.start(spec)
            if plan.vehicles_per_process > 1:
                vehicles = sum(len(hosts) for _, hosts in plan.agent_processes)
                console.print(f"[dim]{vehicles} vehicles in {len(plan.agent_processes)} agent processes: "
                              + "; ".join(f"{name} drives {', '.join(hosts)}" for name, hosts in plan.agent_processes)
                              + "[/]")
            console.print(f"[dim]Zenoh router {plan.endpoint}; processes: "
                          + ", ".join(f"{n}={p}" for n, p in sup.pids().items()) + "[/]")
            wanted = {keys.alive(s, i) for s, i in plan.waits_for}
            deadline = time.monotonic() + start_timeout_s
            while not wanted <= (alive := bus.alive_instances(session, keys.alive_all(), timeout_s=0.5)):
                _raise_if_dead(sup, console)
                if time.monotonic() > deadline:
                    raise LaunchError("not alive after start-up: " + ", ".join(sorted(wanted - alive)))
                time.sleep(0.1)
            console.print(f"All services alive. Audit API: [bold]{plan.api_url}[/] (docs at {plan.api_url}/docs)")
            if plan.api_token:
                console.print(f"[dim]API token (admin): Authorization: Bearer {plan.api_token}[/]")
            yield sup


def run_stack(
    plan: LaunchPlan, experiments: list[Experiment], out_dir: Path, console: Console, *,
    start_timeout_s: float = 60.0,
) -> dict[str, Any]:
    """Start everything, run every experiment, tear everything down; return results.json for these runs."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = out_dir / "results.json"
    wanted_ids = [rid for e in experiments for rid in e.run_ids]
    previous_mtime = results_path.stat().st_mtime_ns if results_path.exists() else None
    with started_stack(plan, out_dir, console, start_timeout_s=start_timeout_s) as sup:
        reported: set[str] = set()
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=console, transient=False) as progress:
            task = progress.add_task("runs", total=len(wanted_ids))
            for experiment, conductor in zip(experiments, plan.conductors, strict=True):
                progress.update(task, description=f"{experiment.scenario.name} · {experiment.mode}")
                sup.start(conductor)
                console.print(f"[dim]sim-conductor pid={sup.pid('sim-conductor')}[/]")
                while (code := sup.wait_exit("sim-conductor")) is None:
                    progress.update(task, completed=_count_done(results_path, wanted_ids, previous_mtime))
                    _report_deaths(sup, console, reported)
                    time.sleep(0.1)
                progress.update(task, completed=_count_done(results_path, wanted_ids, previous_mtime))
                if code != 0:
                    raise LaunchError(
                        f"sim-conductor exited with code {code}:\n{sup.log_tail('sim-conductor', 25)}"
                    )
                sup.forget("sim-conductor")
        # The bridge first, while the router still delivers: it finishes the recordings of what was sent.
        sup.stop("rerun-bridge", grace_s=BRIDGE_STOP_GRACE_S)
    results = json.loads(results_path.read_text(encoding="utf-8"))
    results["runs"] = [r for r in results["runs"] if r["run_id"] in wanted_ids]
    return results


def serve_stack(plan: LaunchPlan, out_dir: Path, console: Console, *, start_timeout_s: float = 60.0) -> None:
    """Start the audit API (and the arbiter, which /replay asks) on a recorded store; serve until interrupted."""
    with started_stack(plan, out_dir, console, start_timeout_s=start_timeout_s) as sup:
        console.print("Serving; Ctrl-C stops.")
        reported: set[str] = set()
        while True:
            _report_deaths(sup, console, reported)
            time.sleep(0.2)


def _report_deaths(sup: Supervisor, console: Console, reported: set[str]) -> None:
    """Restart what may be restarted; name the services that died; stop if the router is gone."""
    for name, dead_code in sup.poll(on_event=lambda m: console.print(f"[yellow]{m}[/]")).items():
        if name == "router" or name.startswith("router-"):
            raise LaunchError(f"the Zenoh {name} exited with code {dead_code}; the run cannot go on")
        if name not in reported:
            reported.add(name)
            console.print(f"[red]{name} died (exit {dead_code}); last log lines:[/]\n{sup.log_tail(name)}")


def _count_done(results_path: Path, wanted_ids: list[str], previous_mtime: int | None) -> int:
    try:
        if previous_mtime is not None and results_path.stat().st_mtime_ns == previous_mtime:
            return 0
        runs = json.loads(results_path.read_text(encoding="utf-8")).get("runs", [])
    except (OSError, json.JSONDecodeError):
        return 0
    return sum(1 for r in runs if r.get("run_id") in wanted_ids)


def install_sigterm_as_interrupt() -> None:
    """Make SIGTERM to the launcher behave like Ctrl-C, so teardown runs either way."""
    def _raise(*_: object) -> None:
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _raise)
