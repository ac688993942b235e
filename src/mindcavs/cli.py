"""`mindcavs` command line: run scenarios on the local stack, check service health, export schemas."""

from __future__ import annotations

import logging
import secrets
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from mindcavs_proto import Keys, ScenarioError, bus, load_scenario
from mindcavs_proto.keys import SERVICES
from mindcavs_proto.settings import ZenohSettings
from mindcavs_proto.zenoh_access import ZenohAccessError, read_password
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from .commands import register_all
from .launcher import (
    BUILT_MODES,
    LATENCY_PROFILES,
    Experiment,
    LaunchError,
    install_sigterm_as_interrupt,
    plan_launch,
    run_stack,
    serve_stack,
)

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)
console = Console()
MODES = ("ia", "fcfs", "marl", "mind")


def _fail(message: str, code: int = 2) -> None:
    console.print(f"[red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


@app.command()
def run(
    scenario: Annotated[str, typer.Option(help="S1, S2, S3, or a path to a scenario TOML file")] = "S2",
    mode: Annotated[str, typer.Option(help="ia | fcfs | marl | mind")] = "mind",
    runs: Annotated[int, typer.Option(min=1, help="number of runs; run i uses seed + i")] = 1,
    seed: Annotated[int, typer.Option(min=0, help="seed of the first run")] = 0,
    out: Annotated[Path, typer.Option(help="output folder (results.json, one folder per run, logs/)")] = Path("runs"),
    rerun: Annotated[str, typer.Option(help="Rerun recording: save | spawn | connect=HOST:PORT | off")] = "save",
    latency_profile: Annotated[str, typer.Option(help="modelled edge latency: paper-vlm (the paper's VLM "
                                                 "figures) | rules-5g (the rules reasoner over 5G)")] = "paper-vlm",
    fault: Annotated[str, typer.Option(help="declared faults in sim time, e.g. arbiter-down@20s:3s (the arbiter "
                                       "is unreachable from 20 s for 3 s); comma-separated for several")] = "",
    keys: Annotated[Path | None, typer.Option(help="a `mindcavs keys init` folder (default: a fresh key set per "
                                              "launch under OUT/keys/)")] = None,
    security: Annotated[bool, typer.Option(help="keys for every participant: every message that steers or records "
                                           "is signed and checked; the router admits only the key set's users")] = True,
    zenoh_access: Annotated[bool, typer.Option(
        help="the router's logins and per-role access rules (--no-zenoh-access: an open router, as one you do not "
             "configure; messages stay signed)")] = True,
    vehicles_per_process: Annotated[int | None, typer.Option(
        min=1, help="vehicles one vehicle-agent process drives (default: 1 up to 8 connected vehicles, else "
        "ceil(n / (2 x CPUs)))")] = None,
    region_routers: Annotated[bool, typer.Option(
        help="with MEC regions: every region after the first gets its own Zenoh router, linked to the road's "
             "router, and its arbiter connects there (regions on separate routers, as on separate machines)")] = False,
) -> None:
    """Start the router and every service as processes, run the scenario, tear down, print a table."""
    logging.basicConfig(level=logging.WARNING)
    if mode not in MODES:
        _fail(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if mode not in BUILT_MODES:
        _fail(f"mode {mode!r} is not built yet (built: {', '.join(BUILT_MODES)})")
    if latency_profile not in LATENCY_PROFILES:
        _fail(f"--latency-profile {latency_profile!r}: choose one of {', '.join(LATENCY_PROFILES)}")
    try:
        spec = load_scenario(scenario)
    except ScenarioError as exc:
        _fail(str(exc))
    if rerun != "off":
        from rerun_bridge.sink import SinkSpec  # the bridge's public setting parser; does not import rerun

        try:
            SinkSpec.parse(rerun)
        except ValueError as exc:
            _fail(f"--rerun: {exc}")
    if fault:
        from sim_conductor.public import FaultSpecError, parse_faults  # the conductor's public fault parser

        try:
            parse_faults(fault)
        except FaultSpecError as exc:
            _fail(f"--fault: {exc}")
    install_sigterm_as_interrupt()
    experiments = [Experiment(scenario, spec, mode, runs, seed)]
    # A fresh admin token per launch: the local API is not open to other users of the machine, and
    # admin routes (replay) work; it is printed next to the API URL.
    console.print(f"[bold]MIND-CAVs[/] {spec.name} ({spec.description}) · mode {mode} · {runs} run(s) from seed {seed}"
                  f" · output {out}/")
    try:
        plan = plan_launch(experiments, out, rerun=rerun, api_token=secrets.token_urlsafe(16),
                           latency_profile=latency_profile, fault=fault, keys=keys, security=security,
                           zenoh_access=zenoh_access, vehicles_per_process=vehicles_per_process,
                           region_routers=region_routers)
        results = run_stack(plan, experiments, out, console)
    except LaunchError as exc:
        _fail(str(exc), code=1)
    except KeyboardInterrupt:
        console.print("[yellow]interrupted; every process has been stopped[/]")
        raise typer.Exit(130) from None
    console.print(results_table(results["runs"]))
    recording = f" · recording: {out}/<run_id>/recording.rrd" if rerun == "save" else ""
    console.print(f"Results: {out / 'results.json'} · telemetry: {out}/<run_id>/telemetry.jsonl{recording} · "
                  f"logs: {out}/logs/")
    first = results["runs"][0]["run_id"] if results["runs"] else "<run_id>"
    hints = [f"ask the audit store: .venv/bin/mindcavs serve --out {out}"]
    if rerun == "save":
        hints.append(f"watch: .venv/bin/rerun {out}/{first}/recording.rrd")
    console.print("Next: " + " · ".join(hints), highlight=False)


@app.command()
def serve(
    out: Annotated[Path, typer.Option(help="a `mindcavs run` output folder; its audit.sqlite")] = Path("runs"),
    db: Annotated[str | None, typer.Option(help="audit store URL instead (sqlite:///…, postgresql…)")] = None,
    api_port: Annotated[int | None, typer.Option(min=1, max=65535, help="API port (default: a free one)")] = None,
    token: Annotated[str | None, typer.Option(help="admin token (default: a fresh one, printed)")] = None,
    read_token: Annotated[str, typer.Option(help="also accept this read-only token")] = "",
    zenoh_access: Annotated[bool, typer.Option(
        help="the router's logins and per-role access rules (--no-zenoh-access: an open router; messages stay "
             "signed)")] = True,
) -> None:
    """Serve the audit API on a finished run's store (with an arbiter for /replay) until Ctrl-C."""
    logging.basicConfig(level=logging.WARNING)
    store = out / "audit.sqlite"
    if db is None and not store.is_file():
        _fail(f"no audit store at {store}; run `mindcavs run --out {out}` first or pass --db URL")
    install_sigterm_as_interrupt()
    plan = plan_launch([], out, api_port=api_port, database_url=db, api_token=token or secrets.token_urlsafe(16),
                       read_token=read_token, zenoh_access=zenoh_access)
    try:
        serve_stack(plan, out, console)
    except LaunchError as exc:
        _fail(str(exc), code=1)
    except KeyboardInterrupt:
        console.print("stopped; every process has been stopped")


def results_table(runs: list[dict[str, Any]]) -> Table:
    """The runs of one invocation as a table (the paper's metrics plus arbitration outcomes)."""
    table = Table(title="MIND-CAVs runs")
    table.add_column("run", no_wrap=True)
    # "ACK / PLAN / NACK" with spaces: on a narrow terminal rich wraps it instead of cutting it to "ACK/PLA…"
    for column in ("completed", "time (s)", "gap viol.", "brakes", "brakes 1 s", "ACK / PLAN / NACK"):
        table.add_column(column, justify="right")
    for r in runs:
        d = r.get("decisions", {})
        table.add_row(
            r["run_id"], "yes" if r["completed"] else "[red]no[/]", f"{r['completion_time_s']:.1f}",
            str(r["gap_violations"]), str(r["unnecessary_braking"]), str(r["unnecessary_braking_windowed"]),
            f"{d.get('ACK', 0)}/{d.get('PLAN', 0)}/{d.get('NACK', 0)}",
        )
    return table


@app.command()
def health(
    service: Annotated[str, typer.Argument(help=f"one of {', '.join(SERVICES)}")],
    instance: Annotated[str | None, typer.Option(help="instance (vehicle id, MEC id); any if omitted")] = None,
    connect: Annotated[str, typer.Option(envvar="MINDCAVS_ZENOH_CONNECT", help="router endpoint")] = (
        "tcp/127.0.0.1:7447"
    ),
    region: Annotated[str, typer.Option(envvar="MINDCAVS_REGION")] = "local",
    timeout_s: Annotated[float, typer.Option(help="liveliness query timeout")] = 2.0,
    zenoh_user: Annotated[str, typer.Option(envvar="MINDCAVS_ZENOH_USERNAME",
                                            help="Zenoh user when the router requires a login (e.g. operator)")] = "",
    zenoh_password_file: Annotated[str, typer.Option(envvar="MINDCAVS_ZENOH_PASSWORD_FILE",
                                                     help="file with that user's password")] = "",
    tls_root_ca: Annotated[str, typer.Option(envvar="MINDCAVS_ZENOH_TLS_ROOT_CA_FILE",
                                             help="CA certificate (PEM) a tls/ endpoint is verified with")] = "",
) -> None:
    """Exit 0 when SERVICE has a liveliness token on the router (used by compose healthchecks)."""
    if service not in SERVICES:
        _fail(f"unknown service {service!r}; known: {', '.join(SERVICES)}")
    keys = Keys(region)
    key = keys.alive(service, instance) if instance else keys.alive_all(service)
    if bool(zenoh_user) != bool(zenoh_password_file):
        _fail("--zenoh-user and --zenoh-password-file go together: give both or neither")
    if zenoh_password_file:
        try:
            read_password(zenoh_password_file)
        except ZenohAccessError as exc:
            _fail(f"--zenoh-password-file: {exc}")
    try:
        login = ZenohSettings(zenoh_connect=connect, zenoh_username=zenoh_user, zenoh_password_file=zenoh_password_file,
                              zenoh_tls_root_ca_file=tls_root_ca)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = str(error["loc"][0]) if error["loc"] else ""
        option = {"zenoh_tls_root_ca_file": "--tls-root-ca", "zenoh_connect": "--connect",
                  "zenoh_username": "--zenoh-user", "zenoh_password_file": "--zenoh-password-file"}.get(field, field)
        _fail(f"{option}: {error['msg'].removeprefix('Value error, ')}")
    try:
        with bus.open_session(login) as session:
            alive = bus.alive_instances(session, key, timeout_s=timeout_s)
    except Exception as exc:  # zenoh raises ZError when the router is unreachable
        _fail(f"cannot reach the Zenoh router at {connect}: {exc}", code=1)
    if not alive:
        console.print(f"{service}: not alive")
        raise typer.Exit(1)
    console.print(f"{service}: alive ({', '.join(sorted(k.rsplit('/', 1)[-1] for k in alive))})")


@app.command("export-schemas")
def export_schemas(out: Annotated[Path, typer.Argument(help="folder for <Type>.schema.json files")]) -> None:
    """Write the JSON Schema of every wire type."""
    from mindcavs_proto.schema import export

    for path in export(out):
        console.print(str(path))


register_all(app)


def main() -> None:  # pragma: no cover - console-script convenience
    sys.exit(app())
