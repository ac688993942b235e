"""`mindcavs keys init DIR`: a trust root and a key + certificate for every participant of a deployment."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer
from mindcavs_proto import ScenarioError, common_regions, load_scenario, region_mec_id
from mindcavs_proto.security import DEFAULT_LIFETIME_S, PARTICIPANTS, SecurityError
from mindcavs_proto.zenoh_access import (
    DEFAULT_ROUTER_LISTEN,
    OPERATOR_ID,
    ZENOH_ROUTER_CONFIG,
    ZenohAccessError,
    region_router_config_name,
    tls_files,
)
from rich.console import Console

from ..keyset import (
    DEFAULT_MEC_IDS,
    issue_key_set,
    missing_identities,
    missing_zenoh_access,
    participants,
    scenario_vehicles,
)

console = Console()
keys_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Keys and certificates of a deployment.")


def register(app: typer.Typer) -> None:
    app.add_typer(keys_app, name="keys")


@keys_app.command("init")
def init(
    folder: Annotated[Path, typer.Argument(help="folder to write (root, trust.json, participants/)")],
    scenario: Annotated[list[str] | None, typer.Option(help="scenario whose connected vehicles get keys "
                                                        "(repeatable; S1..S4 or a TOML path)")] = None,
    vehicles: Annotated[str, typer.Option(help="comma-separated vehicle ids instead of (or besides) scenarios; "
                                          "`V9:emergency` grants the emergency class")] = "",
    mec: Annotated[list[str] | None, typer.Option(help="MEC id (repeatable)")] = None,
    lifetime_days: Annotated[float, typer.Option(min=0.001, help="certificate lifetime")] = DEFAULT_LIFETIME_S / 86_400,
    force: Annotated[bool, typer.Option(help="replace the keys already in FOLDER")] = False,
    region: Annotated[str, typer.Option(help="key-expression region the router's access rules cover")] = "local",
    region_routers: Annotated[bool, typer.Option(help="with MEC regions: also a router login and config "
                                                 "(zenoh-router-<region>.json5) for every region after the first, "
                                                 "for `mindcavs run --region-routers`")] = False,
    router_listen: Annotated[str, typer.Option(help="comma-separated endpoints in the generated router config")] = (
        ",".join(DEFAULT_ROUTER_LISTEN)
    ),
    router_rest: Annotated[str, typer.Option(help="HOST:PORT of zenohd's REST plugin in the router config "
                                             "(compose's healthcheck: 127.0.0.1:8000); empty: none")] = "",
    tls_host: Annotated[list[str] | None, typer.Option(help="host name clients reach the router by: issue a TLS CA "
                                                       "and router certificate for it (repeatable; listen on tls/ "
                                                       "endpoints with --router-listen)")] = None,
    reuse: Annotated[bool, typer.Option(help="a complete key set already in FOLDER is kept (exit 0): compose's "
                                        "keys-init on every `up`")] = False,
    owner: Annotated[list[str] | None, typer.Option(help="ID=UID:GID: chown that participant's files (`*`: every "
                                                    "file); needs root; repeatable")] = None,
) -> None:
    """Issue a new trust root and a key and certificate to every participant (rotation: run it again, --force)."""
    try:
        owners = _owners(owner or [])
    except ValueError as exc:
        console.print(f"[red]--owner: {exc}[/]")
        raise typer.Exit(2) from None
    if (folder / "trust.json").exists() and not force:
        if not reuse:
            console.print(f"[red]{folder} already holds keys; --force replaces them (every service needs the new "
                          "set)[/]")
            raise typer.Exit(2)
    listed: list[tuple[str, bool]] = []
    for item in filter(None, (v.strip() for v in vehicles.split(","))):
        vid, _, perm = item.partition(":")
        if perm not in ("", "emergency"):
            console.print(f"[red]--vehicles {item!r}: the only permission is `emergency`[/]")
            raise typer.Exit(2)
        listed.append((vid, perm == "emergency"))
    try:
        specs = [load_scenario(s) for s in (scenario or ([] if listed else ["S1", "S2", "S3", "S4"]))]
    except ScenarioError as exc:
        console.print(f"[red]{exc}[/]")
        raise typer.Exit(2) from None
    try:
        regions = common_regions(specs)
    except ValueError as exc:
        console.print(f"[red]--scenario: {exc}[/]")
        raise typer.Exit(2) from None
    # one MEC per region of the scenarios (mec-<region>), unless --mec names them
    default_mecs = tuple(region_mec_id(r) for r in regions) or DEFAULT_MEC_IDS
    wanted = participants([*scenario_vehicles(specs), *listed], tuple(mec or default_mecs))
    if reuse and (folder / "trust.json").exists() and not force:
        subjects = [p.subject for p in wanted]
        missing = missing_identities(folder, subjects) + missing_zenoh_access(folder, [*subjects, OPERATOR_ID])
        if tls_host:  # a set made without TLS: its router config listens on tcp/ only
            missing += [f"tls/{name}" for name in ("ca.pem", "router.pem", "router.key")
                        if not (folder / "tls" / name).is_file()]
        linked = regions[1:] if region_routers else ()
        missing += [name for name in map(region_router_config_name, linked) if not (folder / name).is_file()]
        if tls_host:
            missing += [f"tls/{path.name}" for r in linked for path in (tls_files(folder, r).cert_file,
                                                                         tls_files(folder, r).key_file)
                        if not path.is_file()]
        if missing:
            console.print(f"[red]{folder} holds a key set without {', '.join(missing)}: --force replaces it[/]")
            raise typer.Exit(2)
        console.print(f"{folder} already holds a complete key set: kept")
        _chown(folder, owners)
        return
    try:
        bundle = issue_key_set(folder, wanted, region=region, lifetime_s=lifetime_days * 86_400,
                               router_listen=[e.strip() for e in router_listen.split(",") if e.strip()],
                               router_rest=router_rest, tls_hostnames=tls_host or (), mec_regions=regions,
                               region_routers=region_routers)
    except (SecurityError, ZenohAccessError, ValueError) as exc:
        console.print(f"[red]{exc}[/]")
        raise typer.Exit(2) from None
    _chown(folder, owners)
    summary = {
        "folder": str(folder),
        "root": bundle.root.digest,
        "zenoh_router_config": str(folder / ZENOH_ROUTER_CONFIG),
        "participants": {c.subject: {"role": c.role.value, "permissions": list(c.permissions), "cert": c.digest}
                         for c in bundle.certificates},
    }
    console.print_json(json.dumps(summary))


def _owners(items: list[str]) -> dict[str, tuple[int, int]]:
    """`ID=UID:GID` items as {participant id or `*`: (uid, gid)}."""
    owners = {}
    for item in items:
        subject, _, ids = item.partition("=")
        uid, _, gid = ids.partition(":")
        if not subject or not uid.isdigit() or not gid.isdigit():
            raise ValueError(f"{item!r} is not ID=UID:GID")
        owners[subject] = (int(uid), int(gid))
    return owners


def _chown(folder: Path, owners: dict[str, tuple[int, int]]) -> None:
    """Give files to the users that read them (containers run services as different users); the mode stays."""
    if not owners:
        return
    try:
        if "*" in owners:
            for path in [folder, *folder.rglob("*")]:
                os.chown(path, *owners["*"])
        for subject, ids in owners.items():
            for path in (folder / PARTICIPANTS).glob(f"{subject}.*") if subject != "*" else ():
                os.chown(path, *ids)
    except OSError as exc:
        console.print(f"[red]--owner: cannot chown in {folder}: {exc.strerror} (needs root)[/]")
        raise typer.Exit(2) from None
