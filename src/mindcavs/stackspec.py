"""The stack as data: which services run, with which command, settings model and environment.

This is the one description that the local launcher (`mindcavs run`) and `compose.yaml` both follow; the tests in
`tests/unit/deploy/` check compose.yaml against it, and `mindcavs settings-doc` documents it. Like the launcher, it
composes services through processes and environment variables only: settings models are named by import path
(strings) and never imported here.

Everything that differs between running on this machine and running under compose is a `Site` (router endpoint,
output folder, database URL, API bind address, arbiter state folder); every other setting is the same in both.
Run `python -m mindcavs.stackspec compose-override SCENARIO.toml` to get the compose services of a scenario whose
vehicles are not V1 and V2 (see docs/compose.md).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import socket
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from mindcavs_proto import ScenarioSpec, common_regions, load_scenario, region_mec_id, run_id
from mindcavs_proto.scenario import builtin_scenario_names
from mindcavs_proto.security import identity_files
from mindcavs_proto.zenoh_access import ZENOH_ROUTER_CONFIG, password_file, region_router_config_name

from .supervisor import ServiceSpec, python_module

REGION = "local"  # key-expression region of the stack (one MEC coverage area)
MEC_ID = "mec-1"  # the one MEC arbiter of the stack
# The arbiter's latency profiles (ARBITER_LATENCY_PROFILE); the paper's is Table I's and the default.
LATENCY_PROFILES = ("paper-vlm", "rules-5g")
DEFAULT_LATENCY_PROFILE = "paper-vlm"
AUDIT_INSTANCE = "main"  # liveliness instance of cloud-audit
ROUTER_IMAGE = "eclipse/zenoh:1.10.2"  # tag = the eclipse-zenoh Python package's version (a test checks it)
APP_IMAGE = "mindcavs:local"  # the one image built from ./Dockerfile for every service
COMPOSE_KEYS_DIR = "/keys"  # compose's key set: the `keys` volume, written by the one-shot keys-init service
COMPOSE_KEYS_VOLUME = "keys"
KEYS_READY_FILE = f"{COMPOSE_KEYS_DIR}/.ready"  # keys-init's mark that the key set in the volume is complete
ROUTER_CONFIG = f"{COMPOSE_KEYS_DIR}/{ZENOH_ROUTER_CONFIG}"  # the router's users and access rules under compose
ROUTER_REST = "127.0.0.1:8000"  # zenohd's REST plugin in the router container, for its healthcheck only
APP_UID = 1000  # the `mindcavs` user of ./Dockerfile: our services run as it (the conductor as HOST_UID)
COMPOSE_ROUTER_HOST = "zenoh"  # the router's service name: the host its TLS certificate is issued for
COMPOSE_ENDPOINT = f"tls/{COMPOSE_ROUTER_HOST}:7447"  # the router as compose's clients reach it
COMPOSE_ROUTER_LISTEN = "tls/0.0.0.0:7447"
COMPOSE_TLS_ROOT_CA = f"{COMPOSE_KEYS_DIR}/tls/ca.pem"  # the CA keys-init issued the router's certificate with
MAX_RESTARTS = 3  # restarts of a survivable service (launcher and compose alike)
# Fleets up to this size get one agent process per vehicle (S1-S4 have at most 6: their logs stay one per vehicle).
ONE_AGENT_PROCESS_PER_VEHICLE_UP_TO = 8
AGENT_PROCESSES_PER_CPU = 2  # larger fleets: about this many agent processes per CPU, the vehicles spread evenly


@dataclass(frozen=True)
class ServiceType:
    """One kind of service: its package, console script, settings model and env prefix."""

    service: str  # the name in liveliness keys and `mindcavs health SERVICE`
    module: str  # `python -m module`
    script: str  # console script of the same entry point (the container command)
    settings_model: str  # "module:Class" of its pydantic-settings model
    env_prefix: str


SERVICE_TYPES: dict[str, ServiceType] = {
    t.service: t
    for t in (
        ServiceType("cloud-audit", "cloud_audit", "cloud-audit", "cloud_audit.settings:AuditSettings", "AUDIT_"),
        ServiceType("mec-arbiter", "mec_arbiter", "mec-arbiter", "mec_arbiter.settings:ArbiterSettings", "ARBITER_"),
        ServiceType("vehicle-agent", "vehicle_agent", "vehicle-agent", "vehicle_agent.settings:AgentSettings",
                    "AGENT_"),
        ServiceType("sim-conductor", "sim_conductor", "sim-conductor", "sim_conductor.settings:ConductorSettings",
                    "CONDUCTOR_"),
        ServiceType("rerun-bridge", "rerun_bridge", "rerun-bridge", "rerun_bridge.settings:BridgeSettings", "BRIDGE_"),
    )
}
BRIDGE_INSTANCE = "main"  # liveliness instance of the rerun bridge
SERVICE_PREFIXES = {name: t.env_prefix for name, t in SERVICE_TYPES.items()}

# Setting fields whose values depend on where the stack runs; all other settings are identical everywhere.
SITE_SETTINGS = frozenset(
    {"zenoh_connect", "database_url", "api_host", "api_port", "api_tokens", "api_open_reads", "out_dir", "state_dir",
     "key_file", "cert_file", "trust_bundle", "trusted_roots", "zenoh_password_file", "keys_dir",
     "zenoh_tls_root_ca_file"}
)


@dataclass(frozen=True)
class Site:
    """Where the stack runs: the only values that differ between the local launcher and compose."""

    endpoint: str  # Zenoh router endpoint the clients connect to
    out_dir: str  # the conductor's output folder (results.json, one folder per run)
    database_url: str  # the audit store
    api_host: str  # interface the audit API binds to
    api_port: str  # port of the audit API (inside the container under compose)
    state_dir: str  # the arbiter's audit-chain position
    api_tokens: str = ""  # AUDIT_API_TOKENS (`token:scope` pairs); empty = open reading, admin routes off
    api_open_reads: bool = True  # AUDIT_API_OPEN_READS: False = without tokens nobody reads (always passed tokens)
    keys_dir: str = ""  # the launch's key set (`mindcavs keys init`); empty = nothing signed or checked
    trusted_roots: str = ""  # root.cert.json files of earlier key sets (comma-separated), for stored evidence
    zenoh_access: bool = True  # with a key set: the router's logins and access rules (False: an open router)
    tls_root_ca: str = ""  # the CA file clients verify a tls/ endpoint's router with (empty: not TLS)
    # a region's own router (`{region}` filled in) as its arbiter reaches it; empty: a free port on this machine
    region_router_endpoint: str = ""

    @property
    def logins(self) -> bool:
        """Whether services log in to the router (a key set, and the router's access control on)."""
        return bool(self.keys_dir) and self.zenoh_access

    @property
    def api_url(self) -> str:
        host = "127.0.0.1" if self.api_host in ("0.0.0.0", "::") else self.api_host
        return f"http://{host}:{self.api_port}"


COMPOSE_POSTGRES_USER = "mindcavs"
COMPOSE_POSTGRES_DB = "mindcavs"
COMPOSE_SITE = Site(
    endpoint=COMPOSE_ENDPOINT,
    out_dir="/runs",
    database_url=f"postgresql+psycopg://{COMPOSE_POSTGRES_USER}:mindcavs@postgres:5432/{COMPOSE_POSTGRES_DB}",
    api_host="0.0.0.0",
    api_port="8088",
    state_dir="/var/lib/mindcavs/arbiter",
    api_open_reads=False,  # the API is published: reading needs API_TOKENS
    keys_dir=COMPOSE_KEYS_DIR,
    tls_root_ca=COMPOSE_TLS_ROOT_CA,
    region_router_endpoint=f"tls/{COMPOSE_ROUTER_HOST}-{{region}}:7447",  # its certificate's name: zenoh-r2
)


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def local_site(
    out_dir: Path, *, router_port: int | None = None, api_port: int | None = None, database_url: str | None = None,
    api_tokens: str = "", keys_dir: Path | None = None, trusted_roots: Sequence[Path] = (), zenoh_access: bool = True,
) -> Site:
    """The site of `mindcavs run`: a router on a free loopback port, SQLite in the output folder by default."""
    out = out_dir.resolve()
    return Site(
        endpoint=f"tcp/127.0.0.1:{router_port or free_port()}",
        out_dir=str(out),
        database_url=database_url or f"sqlite:///{out / 'audit.sqlite'}",
        api_host="127.0.0.1",
        api_port=str(api_port or free_port()),
        state_dir=str(out / "arbiter-state"),
        api_tokens=api_tokens,
        keys_dir=str(keys_dir.resolve()) if keys_dir is not None else "",
        trusted_roots=",".join(str(p.resolve()) for p in trusted_roots),
        zenoh_access=zenoh_access,
    )


class ExperimentLike(Protocol):
    scenario_ref: str
    scenario: ScenarioSpec
    mode: str
    runs: int
    seed: int


@dataclass(frozen=True)
class Experiment:
    """One scenario x mode with `runs` seeds starting at `seed`: one conductor invocation."""

    scenario_ref: str  # what the user typed: a built-in name or a TOML path (passed to the conductor)
    scenario: ScenarioSpec
    mode: str
    runs: int
    seed: int

    @property
    def run_ids(self) -> list[str]:
        return [run_id(self.scenario.name, self.mode, self.seed + i) for i in range(self.runs)]


@dataclass(frozen=True)
class StackService:
    """One process of the stack: how it starts locally and under compose, and the settings it gets."""

    name: str  # process and log name in the launcher: router, cloud-audit, vehicle-agent-V1, sim-conductor
    compose_name: str  # service name in compose.yaml
    module: str  # started locally as `python -m module *args`
    args: tuple[str, ...] = ()
    type: ServiceType | None = None  # None for the router
    env: Mapping[str, str] = field(default_factory=dict)  # settings as environment variables
    restart: bool = False  # restarted (up to MAX_RESTARTS times) when it dies
    liveliness: tuple[str, str] | None = None  # (service, instance) token it declares once ready
    login: tuple[str, str] | None = None  # (Zenoh user, password file) of a router with access control
    needs: tuple[str, ...] = ()  # names of the services that must be ready before it starts
    # further tokens of a process that hosts several participants (the other vehicles of a vehicle-agents-K)
    more_liveliness: tuple[tuple[str, str], ...] = ()
    hosts: tuple[str, ...] = ()  # the vehicles a vehicle-agent process drives

    @property
    def tokens(self) -> tuple[tuple[str, str], ...]:
        """Every liveliness token the process declares once ready."""
        return (*([self.liveliness] if self.liveliness else []), *self.more_liveliness)

    @property
    def script(self) -> str | None:
        """The container command (a console script); None for the router, which is the eclipse/zenoh image."""
        return self.type.script if self.type else None

    @property
    def compose_restart(self) -> str:
        return f"on-failure:{MAX_RESTARTS}" if self.restart else "no"

    def process_spec(self) -> ServiceSpec:
        """How the local launcher's supervisor starts it."""
        return ServiceSpec(self.name, python_module(self.module, *self.args), env=dict(self.env),
                           restart=self.restart, max_restarts=MAX_RESTARTS)

    def health_argv(self, endpoint: str, region: str = REGION, tls_root_ca: str = "") -> list[str]:
        """The readiness check compose runs in the container (`mindcavs health`); empty when it has none."""
        if self.liveliness is None:
            return []
        service, instance = self.liveliness
        login = ["--zenoh-user", self.login[0], "--zenoh-password-file", self.login[1]] if self.login else []
        tls = ["--tls-root-ca", tls_root_ca] if tls_root_ca else []
        return ["mindcavs", "health", service, "--instance", instance, "--region", region, "--connect", endpoint,
                *login, *tls]


@dataclass(frozen=True)
class Stack:
    """Every process of one launch: long-running services (router first) and the conductors, run one by one."""

    site: Site
    region: str
    services: tuple[StackService, ...]
    conductors: tuple[StackService, ...]

    @property
    def waits_for(self) -> tuple[tuple[str, str], ...]:
        """Liveliness tokens that must exist before the first conductor starts."""
        return tuple(token for s in self.services for token in s.tokens)

    def process_specs(self) -> tuple[ServiceSpec, ...]:
        return tuple(s.process_spec() for s in self.services)

    def conductor_specs(self) -> tuple[ServiceSpec, ...]:
        return tuple(c.process_spec() for c in self.conductors)

    def by_compose_name(self) -> dict[str, StackService]:
        """Services by compose name; the conductor of the first experiment stands for `sim-conductor`."""
        return {s.compose_name: s for s in (*self.services, *self.conductors[:1])}


def agent_compose_name(vehicle_id: str) -> str:
    return f"vehicle-agent-{vehicle_id.lower()}"


def agent_vehicle_ids(experiments: Sequence[ExperimentLike]) -> set[str]:
    """The vehicles that get an agent process: every connected vehicle of the experiments.

    Background vehicles (`connected = false`) have none. An id that is connected in one experiment and background
    in another cannot share one launch (its agent would take part in the other's runs): ValueError naming both.
    """
    connected = {v.vehicle_id: e.scenario_ref for e in experiments for v in e.scenario.vehicles if v.connected}
    for e in experiments:
        for v in e.scenario.vehicles:
            if not v.connected and v.vehicle_id in connected:
                raise ValueError(
                    f"vehicle {v.vehicle_id} is connected in {connected[v.vehicle_id]} but background traffic in "
                    f"{e.scenario_ref}: run them in separate launches, or give background vehicles their own ids"
                )
    return set(connected)


def default_vehicles_per_process(vehicles: int, cpus: int | None = None) -> int:
    """How many vehicles one agent process drives unless told (`mindcavs run --vehicles-per-process`).

    Up to ONE_AGENT_PROCESS_PER_VEHICLE_UP_TO (8) vehicles: one each, as always (the built-in scenarios keep their
    processes and logs). Beyond that, ceil(n / (2 x CPUs)): about two agent processes per CPU, which is all the
    parallelism the machine has, instead of ~125 MB of interpreter, Zenoh and libraries per vehicle.
    """
    if vehicles <= ONE_AGENT_PROCESS_PER_VEHICLE_UP_TO:
        return 1
    return math.ceil(vehicles / (AGENT_PROCESSES_PER_CPU * max(1, cpus or os.cpu_count() or 1)))


def _natural(vehicle_id: str) -> list[Any]:
    """V2 before V10: groups of consecutive vehicles read as V1-V4, V5-V8, ..."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", vehicle_id)]


def agent_groups(vehicle_ids: Sequence[str], per_process: int) -> list[tuple[str, ...]]:
    """The vehicles of each agent process: consecutive ids, `per_process` each (the last may have fewer)."""
    ordered = sorted(vehicle_ids, key=_natural)
    return [tuple(ordered[i:i + per_process]) for i in range(0, len(ordered), per_process)]


def _zenoh_env(kind: ServiceType, site: Site, region: str) -> dict[str, str]:
    p = kind.env_prefix
    # always named (empty: no tls/ endpoint), so the launcher and compose set the same settings
    return {f"{p}ZENOH_CONNECT": site.endpoint, f"{p}ZENOH_MODE": "client", f"{p}REGION": region,
            f"{p}ZENOH_TLS_ROOT_CA_FILE": site.tls_root_ca}


def _identity_env(kind: ServiceType, site: Site, subject: str) -> dict[str, str]:
    """The participant's key, certificate, trust bundle and Zenoh login, when the launch has a key set."""
    if not site.keys_dir:
        return {}
    files = identity_files(Path(site.keys_dir), subject)
    p = kind.env_prefix
    login = {f"{p}ZENOH_USERNAME": subject,
             f"{p}ZENOH_PASSWORD_FILE": str(password_file(Path(site.keys_dir), subject))} if site.logins else {}
    return {f"{p}KEY_FILE": str(files.key_file), f"{p}CERT_FILE": str(files.cert_file),
            f"{p}TRUST_BUNDLE": str(files.trust_bundle), **login,
            **({f"{p}TRUSTED_ROOTS": site.trusted_roots} if site.trusted_roots else {})}


def _login(site: Site, subject: str) -> tuple[str, str] | None:
    """The participant's Zenoh user and password file (its healthcheck logs in with them), with a key set."""
    return (subject, str(password_file(Path(site.keys_dir), subject))) if site.logins else None


def mec_regions(experiments: Sequence[ExperimentLike]) -> tuple[str, ...]:
    """The MEC regions of a launch (one arbiter each); () for the road's one arbiter.

    Experiments of one launch share their arbiters, so they must agree on the regions: ValueError otherwise.
    """
    return common_regions(e.scenario for e in experiments)


def mec_ids(experiments: Sequence[ExperimentLike]) -> list[str]:
    """The MECs of a launch: `mec-1` for one region, else one `mec-<region>` per region."""
    return [region_mec_id(r) for r in mec_regions(experiments)] or [MEC_ID]


def identity_subjects(experiments: Sequence[ExperimentLike], rerun: str = "off") -> list[str]:
    """Every participant a launch of `experiments` needs a key for."""
    return [*sorted(agent_vehicle_ids(experiments)), *mec_ids(experiments), "sim-conductor", "cloud-audit",
            *(["rerun-bridge"] if rerun != "off" else [])]


def build_stack(
    experiments: Sequence[ExperimentLike], site: Site, *, region: str = REGION, resume: bool = False,
    rerun: str = "off", latency_profile: str = DEFAULT_LATENCY_PROFILE, fault: str = "", vehicles_per_process: int = 1,
    region_routers: bool = False,
) -> Stack:
    """The processes of one launch and the environment of each: shared services once, one conductor per experiment.

    `vehicles_per_process` 1 gives every connected vehicle its own `vehicle-agent-<id>` process (compose's layout);
    more puts that many consecutive vehicles into each `vehicle-agents-<k>` process (AGENT_VEHICLES, and their keys
    from AGENT_KEYS_DIR), each vehicle still its own participant with its own liveliness token.

    `rerun` other than "off" (save | spawn | connect=HOST:PORT) adds the Rerun bridge right after the router,
    before everything it records: an observer on the wire that `mindcavs run` starts and compose does not.
    `latency_profile` reaches the arbiter as ARBITER_LATENCY_PROFILE when it is not the default, `fault` (a
    declared fault schedule in sim time, e.g. arbiter-down@20s:3s) the conductors as CONDUCTOR_FAULT when set.
    """
    audit, arbiter, agent, conductor, bridge = (SERVICE_TYPES[n] for n in
                                                ("cloud-audit", "mec-arbiter", "vehicle-agent", "sim-conductor",
                                                 "rerun-bridge"))
    # With a key set the router lets in only its users and applies its default-deny access rules.
    router_config = ("--config", str(Path(site.keys_dir) / ZENOH_ROUTER_CONFIG)) if site.logins else ()
    router = StackService("router", "zenoh", "mindcavs.router", ("--listen", site.endpoint, *router_config))
    observers = [] if rerun == "off" else [
        StackService(
            "rerun-bridge", "rerun-bridge", bridge.module, type=bridge, restart=True,
            env={**_zenoh_env(bridge, site, region), "BRIDGE_OUT_DIR": site.out_dir, "BRIDGE_RERUN": rerun,
                 **_identity_env(bridge, site, "rerun-bridge")},
            liveliness=("rerun-bridge", BRIDGE_INSTANCE), needs=("router",), login=_login(site, "rerun-bridge"),
        )
    ]
    services = [
        router,
        *observers,
        StackService(
            "cloud-audit", "cloud-audit", audit.module, type=audit, restart=True,
            env={**_zenoh_env(audit, site, region), "AUDIT_DATABASE_URL": site.database_url,
                 "AUDIT_API_HOST": site.api_host, "AUDIT_API_PORT": site.api_port,
                 "AUDIT_API_TOKENS": site.api_tokens,
                 "AUDIT_API_OPEN_READS": "true" if site.api_open_reads else "false",
                 **_identity_env(audit, site, "cloud-audit")},
            liveliness=("cloud-audit", AUDIT_INSTANCE), needs=("router",), login=_login(site, "cloud-audit"),
        ),
    ]
    # One arbiter for the road, or one per MEC region, each with its own MEC id (audit chain) and state folder.
    regions = mec_regions(experiments)
    if region_routers and not regions:
        raise ValueError("--region-routers needs a scenario with MEC regions ([regions])")
    linked: dict[str, str] = {}  # region -> endpoint of its own router (every region after the first)
    for index, r in enumerate(regions[1:] if region_routers else (), 1):
        linked[r] = (site.region_router_endpoint.format(region=r) if site.region_router_endpoint
                     else f"tcp/127.0.0.1:{free_port()}")
        config = (("--config", str(Path(site.keys_dir) / region_router_config_name(r))) if site.logins else ())
        services.insert(index, StackService(f"router-{r}", f"{COMPOSE_ROUTER_HOST}-{r}", "mindcavs.router",
                                            ("--listen", linked[r], "--connect", site.endpoint, *config),
                                            needs=("router",)))
    for index, (served, mec_id) in enumerate([(r, region_mec_id(r)) for r in regions] or [(None, MEC_ID)]):
        own_router = {"ARBITER_ZENOH_CONNECT": linked[served]} if served in linked else {}
        services.append(StackService(
            "mec-arbiter" if served is None else f"mec-arbiter-{served}",
            # under compose the first region's arbiter is compose.yaml's `mec-arbiter`, given its region
            "mec-arbiter" if index == 0 else f"mec-arbiter-{served}", arbiter.module, type=arbiter,
            restart=True,
            env={**_zenoh_env(arbiter, site, region), "ARBITER_MEC_ID": mec_id, "ARBITER_STATE_DIR": site.state_dir,
                 **({"ARBITER_MEC_REGION": served} if served is not None else {}), **own_router,
                 **({"ARBITER_LATENCY_PROFILE": latency_profile} if latency_profile != DEFAULT_LATENCY_PROFILE
                    else {}),
                 **_identity_env(arbiter, site, mec_id)},
            liveliness=("mec-arbiter", mec_id), needs=("router", f"router-{served}") if own_router else ("router",),
            login=_login(site, mec_id),
        ))
    if vehicles_per_process < 1:
        raise ValueError(f"vehicles per process must be at least 1, not {vehicles_per_process}")
    if vehicles_per_process == 1:
        for vehicle_id in sorted(agent_vehicle_ids(experiments)):
            services.append(StackService(
                f"vehicle-agent-{vehicle_id}", agent_compose_name(vehicle_id), agent.module, type=agent,
                env={**_zenoh_env(agent, site, region), "AGENT_VEHICLE_ID": vehicle_id,
                     **_identity_env(agent, site, vehicle_id)},
                liveliness=("vehicle-agent", vehicle_id), needs=("router",), login=_login(site, vehicle_id),
                hosts=(vehicle_id,),
            ))
    else:
        for k, group in enumerate(agent_groups(sorted(agent_vehicle_ids(experiments)), vehicles_per_process), 1):
            # A router with access control admits each vehicle only as itself: every hosted vehicle logs in
            # with its own password from the key set, in a Zenoh session of its own (docs/vehicle.md).
            services.append(StackService(
                f"vehicle-agents-{k}", f"vehicle-agents-{k}", agent.module, type=agent,
                env={**_zenoh_env(agent, site, region), "AGENT_VEHICLES": ",".join(group),
                     **({"AGENT_KEYS_DIR": site.keys_dir} if site.keys_dir else {}),
                     **({"AGENT_ZENOH_LOGIN_PER_VEHICLE": "true"} if site.logins else {})},
                liveliness=("vehicle-agent", group[0]), more_liveliness=tuple(("vehicle-agent", v) for v in group[1:]),
                needs=("router",), login=_login(site, group[0]), hosts=group,
            ))
    ready = tuple(s.name for s in services if s.liveliness)
    conductors = tuple(
        StackService(
            "sim-conductor", "sim-conductor", conductor.module, type=conductor,
            env={**_zenoh_env(conductor, site, region), "CONDUCTOR_SCENARIO": e.scenario_ref,
                 "CONDUCTOR_MODE": e.mode, "CONDUCTOR_RUNS": str(e.runs), "CONDUCTOR_SEED": str(e.seed),
                 "CONDUCTOR_OUT_DIR": site.out_dir, "CONDUCTOR_RESUME": "true" if resume else "false",
                 **({"CONDUCTOR_FAULT": fault} if fault else {}),
                 **_identity_env(conductor, site, "sim-conductor")},
            needs=ready,
        )
        for e in experiments
    )
    return Stack(site, region, tuple(services), conductors)


# ---- compose -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ComposeVariable:
    """A variable compose.yaml interpolates (from the shell or `.env`); none of them reaches a service unrenamed."""

    name: str
    default: str
    meaning: str


COMPOSE_VARIABLES = (
    ComposeVariable("SCENARIO", "S2", "Scenario the conductor runs: S1, S2, S3, or a TOML path inside the container "
                    "(see docs/compose.md for your own scenarios) -> CONDUCTOR_SCENARIO"),
    ComposeVariable("MODE", "mind", "Coordination mode: ia or mind (fcfs, marl once built) -> CONDUCTOR_MODE"),
    ComposeVariable("RUNS", "1", "Number of runs; run i uses SEED + i -> CONDUCTOR_RUNS"),
    ComposeVariable("SEED", "0", "Seed of the first run -> CONDUCTOR_SEED"),
    ComposeVariable("RESUME", "false", "true: keep runs already in results.json instead of redoing them "
                    "-> CONDUCTOR_RESUME"),
    ComposeVariable("RESULTS_DIR", "./runs", "Host folder mounted at /runs: results.json, one folder per run"),
    ComposeVariable("HOST_UID", "1000", "User id the conductor writes RESULTS_DIR as (set to `id -u` on Linux)"),
    ComposeVariable("HOST_GID", "1000", "Group id the conductor writes RESULTS_DIR as (set to `id -g` on Linux)"),
    ComposeVariable("API_PORT", "8088", "Host port of the cloud-audit HTTP API (/health, /runs, /docs)"),
    ComposeVariable("API_TOKENS", "", "token:scope pairs the audit API accepts (scopes read, admin), e.g. "
                    "`$(openssl rand -hex 16):read`; empty: every route answers 401 -> AUDIT_API_TOKENS"),
    ComposeVariable("POSTGRES_PASSWORD", "mindcavs", "Password of the `mindcavs` PostgreSQL user (URL-safe "
                    "characters only: it is part of AUDIT_DATABASE_URL)"),
    ComposeVariable("VIEWER_PORT", "9090", "Host port of the Rerun web viewer (profile `viewer`)"),
    ComposeVariable("VIEWER_GRPC_PORT", "9876", "Host port of the Rerun viewer's gRPC proxy (profile `viewer`)"),
)

# Environment that compose sets and that is no MIND-CAVs setting: the official images' own variables.
COMPOSE_IMAGE_ENV = {
    "postgres": frozenset({"POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"}),
    "zenoh": frozenset({"RUST_LOG"}),
}
# Compose services that are infrastructure of the compose stack only (the launcher has SQLite and no viewer).
COMPOSE_INFRA = {"postgres": "the audit store (AUDIT_DATABASE_URL)", "viewer": "Rerun web viewer, profile `viewer`",
                 "keys-init": "`mindcavs keys init /keys --reuse` into the `keys` volume (keys, Zenoh logins, the "
                              "router's config), then idle: healthy once the key set is complete"}
COMPOSE_EXTRA_NEEDS = {"cloud-audit": ("postgres",)}  # compose-only start-order edges
COMPOSE_OUTPUT_DIRS = frozenset({"./runs"})  # bind-mounted host folders that a run creates


# One `mindcavs health` check costs ~0.4 s of CPU (Python start-up and a Zenoh session): every 5 s is cheap
# enough to leave running beside a run on two cores, and start-up still takes only seconds.
HEALTHCHECK_TIMING = {"interval": "5s", "timeout": "10s", "retries": 12, "start_period": "30s"}


def _compose_app(service: StackService, volumes: Sequence[str], router: str = "zenoh") -> dict[str, Any]:
    """One of our services (the app image) as compose writes it: command, settings, volumes, the router it needs
    healthy first, and its `mindcavs health` check against the endpoint it connects to."""
    endpoint = next((v for k, v in service.env.items() if k.endswith("ZENOH_CONNECT")), COMPOSE_ENDPOINT)
    return {
        "build": {"context": ".", "dockerfile": "Dockerfile"},
        "image": APP_IMAGE,
        "init": True,
        "command": [service.script],
        **({"restart": service.compose_restart} if service.restart else {}),
        "environment": dict(service.env),
        "volumes": list(volumes),
        "depends_on": {router: {"condition": "service_healthy"}},
        "healthcheck": {"test": ["CMD", *service.health_argv(endpoint, tls_root_ca=COMPOSE_TLS_ROOT_CA)],
                        **HEALTHCHECK_TIMING},
    }


KEYS_MOUNT = f"{COMPOSE_KEYS_VOLUME}:{COMPOSE_KEYS_DIR}:ro"


def compose_agent(service: StackService) -> dict[str, Any]:
    """A vehicle agent as a compose service, exactly as compose.yaml writes V1 and V2 (a test checks both)."""
    return _compose_app(service, [KEYS_MOUNT])


def compose_region_router(region: str) -> dict[str, Any]:
    """A region's own router (eclipse/zenoh) on keys-init's zenoh-router-<region>.json5, linked to the road's."""
    return {
        "image": ROUTER_IMAGE,
        "command": ["-c", f"{COMPOSE_KEYS_DIR}/{region_router_config_name(region)}", "-e", COMPOSE_ENDPOINT],
        "volumes": [KEYS_MOUNT],
        "depends_on": {"zenoh": {"condition": "service_healthy"}},
        "healthcheck": {"test": ["CMD", "wget", "-q", "-O", "/dev/null", f"http://{ROUTER_REST}/@/*/router"],
                        **HEALTHCHECK_TIMING},
    }


def keys_init_command(scenario_paths: Sequence[str] = (), *, regions: bool = False,
                      region_routers: bool = False) -> list[str]:
    """compose's keys-init: the key set of the built-in scenarios' vehicles (and those of `scenario_paths`, files
    inside the container), kept when the volume already holds it, each service's files given to its user.

    A scenario with MEC regions (`regions`) cannot share a key set with the built-in ones (one MEC for the road):
    its set has its own vehicles, V1 and V2 (compose.yaml's agents) and one MEC per region.
    """
    scenarios = [a for path in scenario_paths for a in ("--scenario", path)]
    if scenarios and not regions:  # given scenarios replace keys init's default (the built-in ones): name those too
        scenarios = [a for name in builtin_scenario_names() for a in ("--scenario", name)] + scenarios
    if regions:
        scenarios += ["--vehicles", "V1,V2", *(["--region-routers"] if region_routers else [])]
    return ["mindcavs", "keys", "init", COMPOSE_KEYS_DIR, "--reuse", "--router-rest", ROUTER_REST,
            "--tls-host", COMPOSE_ROUTER_HOST, "--router-listen", COMPOSE_ROUTER_LISTEN, *scenarios,
            "--owner", f"*={APP_UID}:{APP_UID}", "--owner", "sim-conductor=${HOST_UID:-1000}:${HOST_GID:-1000}"]


def compose_override(scenario_ref: str, scenario: ScenarioSpec, *, container_path: str | None = None,
                     region_routers: bool = False) -> dict[str, Any]:
    """compose services for a scenario whose vehicles compose.yaml does not have (it has V1 and V2).

    One `vehicle-agent-<id>` per further vehicle, the scenario file mounted read-only into the conductor, the
    conductor's CONDUCTOR_SCENARIO pointing at it, and the conductor waiting for every agent. A scenario with MEC
    regions also gets one arbiter per region (the first is compose.yaml's `mec-arbiter`, given its region), and
    with `region_routers` every later region its own router `zenoh-<region>` linked to the road's, over TLS.
    """
    stack = build_stack([Experiment(scenario_ref, scenario, "mind", 1, 0)], COMPOSE_SITE,
                        region_routers=region_routers)
    target = container_path or f"/scenarios/{Path(scenario_ref).name}"
    services: dict[str, Any] = {}
    depends: dict[str, Any] = {}
    volumes: dict[str, Any] = {}
    arbiters = [s for s in stack.services if s.type is not None and s.type.service == "mec-arbiter"]
    compose_names = {s.name: s.compose_name for s in stack.services}
    for s in stack.services:
        if s.type is None and s.compose_name != "zenoh":  # a region's own router
            services[s.compose_name] = compose_region_router(s.name.removeprefix("router-"))
    for index, s in enumerate(arbiters if scenario.regions is not None else ()):
        if index == 0:  # compose.yaml's arbiter, on its `arbiter-state`: only what differs (MEC id, region, check)
            full = _compose_app(s, [KEYS_MOUNT])
            services[s.compose_name] = {k: full[k] for k in ("environment", "healthcheck")}
        else:  # each later region's MEC a machine of its own: its own chain position, behind its own router if any
            volume = f"arbiter-state-{s.env['ARBITER_MEC_REGION']}"
            volumes[volume] = {}
            router = next((compose_names[n] for n in s.needs if n != "router"), "zenoh")
            services[s.compose_name] = _compose_app(s, [f"{volume}:{COMPOSE_SITE.state_dir}", KEYS_MOUNT], router)
        depends[s.compose_name] = {"condition": "service_healthy"}
    for s in stack.services:
        if s.type is None or s.type.service != "vehicle-agent":
            continue
        depends[s.compose_name] = {"condition": "service_healthy"}
        if s.compose_name not in ("vehicle-agent-v1", "vehicle-agent-v2"):
            services[s.compose_name] = compose_agent(s)
    conductor: dict[str, Any] = {"depends_on": depends}
    if Path(scenario_ref).suffix == ".toml":
        source = Path(scenario_ref).as_posix()
        if not source.startswith(("/", "./", "../")):
            source = f"./{source}"  # a bare name would be a named volume
        conductor["environment"] = {"CONDUCTOR_SCENARIO": target}
        conductor["volumes"] = [f"{source}:{target}:ro"]
        # Its vehicles need keys and logins too: keys-init reads the same file.
        services["keys-init"] = {"command": keys_init_command([target], regions=scenario.regions is not None,
                                                              region_routers=region_routers),
                                 "volumes": [f"{source}:{target}:ro"]}
    services["sim-conductor"] = conductor
    return {"services": services, **({"volumes": volumes} if volumes else {})}


def _yaml(data: Any) -> str:
    import yaml  # PyYAML: a dependency of the test tools and of this command only

    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mindcavs.stackspec", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    override = sub.add_parser("compose-override", help="compose services for a scenario's vehicles (YAML on stdout)")
    override.add_argument("scenario", help="S1, S2, S3 or a scenario TOML path relative to the repository root")
    override.add_argument("--region-routers", action="store_true",
                          help="with MEC regions: every region after the first behind its own router (zenoh-<region>)")
    args = parser.parse_args(argv)
    try:
        spec = load_scenario(args.scenario)
    except Exception as exc:  # ScenarioError and file errors: one line for the user
        sys.stderr.write(f"{exc}\n")
        return 2
    if args.region_routers and spec.regions is None:
        sys.stderr.write(f"--region-routers: {args.scenario} has no MEC regions ([regions])\n")
        return 2
    flags = " --region-routers" if args.region_routers else ""
    sys.stdout.write(f"# Generated by `python -m mindcavs.stackspec compose-override {args.scenario}{flags}`.\n"
                     + _yaml(compose_override(args.scenario, spec, region_routers=args.region_routers)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
