"""Who gets a key in a launch, and the fresh key set `mindcavs run` makes for each launch (unless given one)."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from pathlib import Path

from mindcavs_proto import ScenarioSpec
from mindcavs_proto.security import (
    BUNDLE,
    DEFAULT_LIFETIME_S,
    PERMISSION_EMERGENCY,
    ROOT_CERT,
    Participant,
    Role,
    TrustBundle,
    identity_files,
    issue_deployment,
)
from mindcavs_proto.zenoh_access import DEFAULT_ROUTER_LISTEN, ZENOH_ROUTER_CONFIG, issue_zenoh_access, password_file

CONDUCTOR_ID = "sim-conductor"
CLOUD_AUDIT_ID = "cloud-audit"
RERUN_BRIDGE_ID = "rerun-bridge"
DEFAULT_MEC_IDS = ("mec-1",)
KEYS_FOLDER = "keys"  # under a launch's output folder: one key set per launch, named by its UTC start time


def participants(vehicles: Iterable[tuple[str, bool]], mec_ids: Sequence[str] = DEFAULT_MEC_IDS) -> list[Participant]:
    """Every participant: vehicles (id, may use emergency priority), MECs, the conductor, cloud-audit, the bridge."""
    may_use_emergency: dict[str, bool] = {}
    for vid, emergency in vehicles:  # a vehicle named twice (a scenario and --vehicles) keeps a grant either gives
        may_use_emergency[vid] = may_use_emergency.get(vid, False) or emergency
    out = [
        Participant(vid, Role.VEHICLE, (PERMISSION_EMERGENCY,) if emergency else ())
        for vid, emergency in sorted(may_use_emergency.items())
    ]
    out += [Participant(m, Role.MEC) for m in mec_ids]
    out += [
        Participant(CONDUCTOR_ID, Role.CONDUCTOR),
        Participant(CLOUD_AUDIT_ID, Role.CLOUD_AUDIT),
        Participant(RERUN_BRIDGE_ID, Role.RERUN_BRIDGE),
    ]
    return out


def scenario_vehicles(specs: Iterable[ScenarioSpec]) -> list[tuple[str, bool]]:
    """Connected vehicles of the scenarios; a vehicle whose scenario gives it the emergency class may claim it."""
    found: dict[str, bool] = {}
    for spec in specs:
        for v in spec.vehicles:
            if v.connected:
                found[v.vehicle_id] = found.get(v.vehicle_id, False) or v.priority_class == "emergency"
    return sorted(found.items())


def issue_key_set(
    folder: Path, wanted: Sequence[Participant], *, region: str = "local", lifetime_s: float = DEFAULT_LIFETIME_S,
    router_listen: Sequence[str] = DEFAULT_ROUTER_LISTEN, router_rest: str = "", tls_hostnames: Sequence[str] = (),
    mec_regions: Sequence[str] = (), region_routers: bool = False,
) -> TrustBundle:
    """Keys and certificates (signing) plus Zenoh passwords, users file and router config (transport access)."""
    bundle = issue_deployment(folder, wanted, lifetime_s=lifetime_s)
    issue_zenoh_access(folder, [(p.subject, p.role) for p in wanted], region=region, listen=router_listen,
                       rest_http_port=router_rest, tls_hostnames=tls_hostnames, mec_regions=mec_regions,
                       region_routers=region_routers)
    return bundle


def fresh_key_set(
    out_dir: Path, specs: Iterable[ScenarioSpec], mec_ids: Sequence[str] = DEFAULT_MEC_IDS, *, region: str = "local",
    mec_regions: Sequence[str] = (), region_routers: bool = False,
) -> Path:
    """A new root and identities for this launch, in `<out>/keys/<UTC time>/`; returns that folder."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    folder = out_dir / KEYS_FOLDER / stamp
    n = 1
    while folder.exists():  # two launches in one second
        folder = out_dir / KEYS_FOLDER / f"{stamp}-{n}"
        n += 1
    issue_key_set(folder, participants(scenario_vehicles(specs), mec_ids), region=region, mec_regions=mec_regions,
                  region_routers=region_routers)
    return folder


def earlier_roots(out_dir: Path, current: Path) -> list[Path]:
    """Root certificates of the output folder's earlier key sets: stored evidence they signed stays verifiable."""
    base = out_dir / KEYS_FOLDER
    if not base.is_dir():
        return []
    return sorted(p / ROOT_CERT for p in base.iterdir()
                  if (p / ROOT_CERT).is_file() and p.resolve() != current.resolve())


def missing_identities(folder: Path, subjects: Iterable[str]) -> list[str]:
    """Subjects of `subjects` the key set has no key or certificate for (and `trust.json` if it is missing)."""
    missing = [] if (folder / BUNDLE).is_file() else [BUNDLE]
    for subject in subjects:
        files = identity_files(folder, subject)
        if not (files.key_file.is_file() and files.cert_file.is_file()):
            missing.append(subject)
    return missing


def missing_zenoh_access(folder: Path, subjects: Iterable[str]) -> list[str]:
    """What of the Zenoh access files the key set lacks: the router config, a participant's password file."""
    missing = [] if (folder / ZENOH_ROUTER_CONFIG).is_file() else [ZENOH_ROUTER_CONFIG]
    return missing + [password_file(folder, s).name for s in subjects if not password_file(folder, s).is_file()]
