"""Who may connect to the Zenoh router and what each participant may send and receive there (default deny)."""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .keys import Keys, handover_all_regions, region_mec_id
from .security import PARTICIPANTS, Role

ZENOH_USERS = "zenoh-users.txt"  # the router's usrpwd dictionary: `user:password`, one a line
ZENOH_ROUTER_CONFIG = "zenoh-router.json5"  # a complete router config: listen, auth, access control
PASSWORD_SUFFIX = ".zenoh-password"
TLS_FOLDER = "tls"  # the router's TLS certificate and key and the CA clients verify it with (opt-in)
TLS_CA = "ca.pem"
TLS_ROUTER_CERT = "router.pem"
TLS_ROUTER_KEY = "router.key"
TLS_LIFETIME_DAYS = 365
# A Zenoh-only user (no signing key): the launcher and `mindcavs health` read liveliness with it, nothing else.
OPERATOR_ID = "operator"
OPERATOR_ROLE = "operator"
DEFAULT_ROUTER_LISTEN = ("tcp/0.0.0.0:7447",)  # compose's; the local launcher's router overrides it (--listen)
# A region's own router, linked to the road's: it logs in there as `router-<region>` with the rights of the MEC
# behind it, and its own config (zenoh-router-<region>.json5) only logs its clients in.
REGION_ROUTER_ROLE = "region-router"


def region_router_id(region: str) -> str:
    return f"router-{region}"


def region_router_config_name(region: str) -> str:
    return f"zenoh-router-{region}.json5"

# Zenoh ACL message types. A router checks a message twice: when it comes in from the sender's session
# (ingress, matched against the sender's username) and when it goes out to a receiver's session (egress,
# matched against the receiver's username). So every participant has what it may send and what it may receive.
PUT = "put"
QUERY = "query"
REPLY = "reply"
SUBSCRIBE = "declare_subscriber"
QUERYABLE = "declare_queryable"
TOKEN = "liveliness_token"
WATCH = "declare_liveliness_subscriber"
ASK_ALIVE = "liveliness_query"


class ZenohAccessError(ValueError):
    """A credential or the access configuration cannot be used; the message names the file."""


@dataclass(frozen=True)
class Grants:
    """What one participant may do on the router: message type -> key expressions, per direction."""

    send: Mapping[str, tuple[str, ...]]  # what the router accepts from it (ingress)
    receive: Mapping[str, tuple[str, ...]]  # what the router forwards to it (egress)


def _grants(send: dict[str, list[str]], receive: dict[str, list[str]]) -> Grants:
    return Grants({m: tuple(k) for m, k in send.items() if k}, {m: tuple(k) for m, k in receive.items() if k})


def grants(subject: str, role: Role | str, keys: Keys, mec_regions: Sequence[str] = ()) -> Grants:
    """The rights of one participant, derived from the key table of docs/protocol.md.

    A subscription or queryable on a wildcard needs a rule whose key expression includes that wildcard (Zenoh
    matches a declaration only against a rule that is a superset of it), hence `control_all()` and friends.
    A publisher must also *receive* the subscriptions on what it publishes (declare_subscriber, egress): a client
    sends a put only once it knows of a matching subscriber, so without them nothing leaves the publisher. Likewise
    a querier receives the queryables it asks. Knowing that a subscriber or queryable exists is all that grants.
    """
    k = keys
    role = Role(role) if role not in (OPERATOR_ROLE, REGION_ROUTER_ROLE) else role
    watch_only: list[str] = []
    # With several MEC regions, each region's arbiter endpoints are under that region's prefix (the road's keys
    # hold everything else); with one, the road's own.
    arbiters = [Keys(r) for r in mec_regions] or [k]
    if role is Role.VEHICLE:
        own_alive = k.alive("vehicle-agent", subject)
        watch_only = [k.alive_all("mec-arbiter")]
        asked = [a.arbiter_request(subject) for a in arbiters]
        return _grants(
            {PUT: [k.control(subject), k.intent(subject)], QUERY: asked,
             SUBSCRIBE: [k.tick()], TOKEN: [own_alive], WATCH: watch_only, ASK_ALIVE: [*watch_only, own_alive]},
            {PUT: [k.tick()], REPLY: asked, TOKEN: [*watch_only, own_alive],
             SUBSCRIBE: [k.control_all(), k.intent_all()], QUERYABLE: [a.arbiter_request_all() for a in arbiters]},
        )
    if role is Role.MEC:
        own_alive = k.alive("mec-arbiter", subject)
        region = next((r for r in mec_regions if region_mec_id(r) == subject), None)
        a = Keys(region) if region is not None else k
        served = [a.arbiter_request_all(), a.arbiter_status(), k.arbiter_replay()]
        watch_only = [k.alive_all("vehicle-agent"), k.alive_all("cloud-audit")]
        # a region's arbiter hands its boundary plans to the others (it listens to every region's from its start,
        # before it knows the run's regions) and watches whether they are alive
        handover = [handover_all_regions()] if region is not None else []
        own_handover = [a.arbiter_handover()] if region is not None else []
        if region is not None:
            watch_only.append(k.alive_all("mec-arbiter"))
        return _grants(
            {QUERYABLE: served, REPLY: served,
             PUT: [k.audit(subject), k.audit_checkpoint(subject), a.arbiter_batch_decided(), *own_handover],
             SUBSCRIBE: [k.tick(), k.audit_ack(subject), k.run_result_all(), *handover],
             QUERY: [k.audit_ack(subject)],
             TOKEN: [own_alive], WATCH: watch_only, ASK_ALIVE: [*watch_only, own_alive]},
            {QUERY: served, PUT: [k.tick(), k.audit_ack(subject), k.run_result_all(), *handover],
             REPLY: [k.audit_ack(subject)], TOKEN: [*watch_only, own_alive],
             # the neighbours' subscriptions to every region's sets (a wildcard) are what its own sets go out to
             SUBSCRIBE: [k.audit_all(), k.audit_checkpoint_all(), a.arbiter_batch_decided(), *own_handover,
                         *handover],
             QUERYABLE: [k.audit_ack_all()]},
        )
    if role is Role.CONDUCTOR:
        own_alive = k.alive("sim-conductor", "main")
        watch_only = [k.alive_all("vehicle-agent"), k.alive_all("mec-arbiter"), k.alive_all("cloud-audit")]
        notices = list(dict.fromkeys([k.arbiter_batch_decided(), *(a.arbiter_batch_decided() for a in arbiters)]))
        statuses = [a.arbiter_status() for a in arbiters]
        return _grants(
            {PUT: [k.tick(), k.bsm_all(), k.telemetry(), k.manifest_all(), k.run_result_all()],
             SUBSCRIBE: [k.control_all(), *notices], QUERY: statuses,
             TOKEN: [own_alive], WATCH: watch_only, ASK_ALIVE: [*watch_only, own_alive]},
            {PUT: [k.control_all(), *notices], REPLY: statuses,
             TOKEN: [*watch_only, own_alive],
             SUBSCRIBE: [k.tick(), k.bsm_all(), k.telemetry(), k.manifest_all(), k.run_result_all()],
             QUERYABLE: statuses},
        )
    if role is Role.CLOUD_AUDIT:
        own_alive = k.alive("cloud-audit", "main")
        ingested = [k.audit_all(), k.audit_checkpoint_all(), k.manifest_all(), k.run_result_all(), k.telemetry()]
        return _grants(
            {SUBSCRIBE: ingested, QUERYABLE: [k.audit_ack_all()], REPLY: [k.audit_ack_all()],
             PUT: [k.audit_ack_all()], QUERY: [k.arbiter_replay()], TOKEN: [own_alive], ASK_ALIVE: [own_alive]},
            {PUT: ingested, QUERY: [k.audit_ack_all()], REPLY: [k.arbiter_replay()], TOKEN: [own_alive],
             SUBSCRIBE: [k.audit_ack_all()], QUERYABLE: [k.arbiter_replay()]},
        )
    if role is Role.RERUN_BRIDGE:
        own_alive = k.alive("rerun-bridge", "main")
        recorded = [k.manifest_all(), k.tick(), k.control_all(), k.intent_all(), k.audit_all(), k.run_result_all()]
        return _grants(
            {SUBSCRIBE: recorded, TOKEN: [own_alive], ASK_ALIVE: [own_alive]},
            {PUT: recorded, TOKEN: [own_alive]},
        )
    if role == OPERATOR_ROLE:
        return _grants({WATCH: [k.alive_all()], ASK_ALIVE: [k.alive_all()]}, {TOKEN: [k.alive_all()]})
    if role == REGION_ROUTER_ROLE:
        # what its region's arbiter may send and receive, as the road's router sees that link
        region = next((r for r in mec_regions if region_router_id(r) == subject), None)
        if region is None:
            raise ZenohAccessError(f"region router {subject!r} serves none of the regions {list(mec_regions)}")
        return grants(region_mec_id(region), Role.MEC, keys, mec_regions)
    raise ZenohAccessError(f"role {role} has no Zenoh rights")


def access_control(
    participants: Iterable[tuple[str, Role | str]], keys: Keys, mec_regions: Sequence[str] = (),
) -> dict[str, Any]:
    """The router's `access_control` section: default deny, one subject (by username) and its rules each."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for subject, role in participants:
        g = grants(subject, role, keys, mec_regions)
        ids = []
        for flow, table in (("ingress", g.send), ("egress", g.receive)):
            for message, key_exprs in sorted(table.items()):
                rule_id = f"{subject} {flow} {message}"
                rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": list(key_exprs)})
                ids.append(rule_id)
        subjects.append({"id": subject, "usernames": [subject]})
        policies.append({"id": subject, "rules": ids, "subjects": [subject]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(
    users_file: Path, participants: Iterable[tuple[str, Role | str]], keys: Keys,
    listen: Sequence[str] = DEFAULT_ROUTER_LISTEN, rest_http_port: str = "", tls: RouterTls | None = None,
    mec_regions: Sequence[str] = (),
) -> dict[str, Any]:
    """A complete Zenoh router config: listen, no multicast scouting, usrpwd users, default-deny access control.

    `rest_http_port` (e.g. 127.0.0.1:8000) adds zenohd's REST plugin, which compose's router healthcheck asks;
    zenoh-python (the launcher's router) loads no plugins and ignores it.
    """
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users_file)}}},
        "access_control": access_control(participants, keys, mec_regions),
    }
    if rest_http_port:
        config["plugins"] = {"rest": {"__required__": True, "http_port": rest_http_port}}
    if tls is not None:
        config["transport"]["link"] = {"tls": {"listen_certificate": str(tls.cert_file),
                                               "listen_private_key": str(tls.key_file)}}
    return config


@dataclass(frozen=True)
class RouterTls:
    """Where the router's TLS certificate and key are, and the CA file clients verify the router with."""

    ca_file: Path
    cert_file: Path
    key_file: Path


def tls_files(folder: Path, region: str | None = None) -> RouterTls:
    """The road router's TLS files, or with `region` those of that region's own router (same CA)."""
    base = folder / TLS_FOLDER
    if region is None:
        return RouterTls(base / TLS_CA, base / TLS_ROUTER_CERT, base / TLS_ROUTER_KEY)
    return RouterTls(base / TLS_CA, base / f"{region_router_id(region)}.pem", base / f"{region_router_id(region)}.key")


def region_router_tls_hosts(tls_hostnames: Sequence[str], region: str) -> list[str]:
    """The names a region's own router is reached by: `<host>-<region>` for every name of the road's router
    (compose's `zenoh` -> `zenoh-r2`), so its certificate cannot stand in for the road's router."""
    return [f"{h}-{region}" for h in tls_hostnames]


def issue_router_tls(folder: Path, hostnames: Sequence[str], *, lifetime_days: float = TLS_LIFETIME_DAYS,
                     regions: Sequence[str] = ()) -> RouterTls:
    """A CA and a router certificate for `hostnames` (the names clients connect to, e.g. zenoh, localhost), and
    one for each of `regions`' own routers (`region_router_tls_hosts`); returns the road router's files.

    ECDSA P-256: what every TLS stack verifies. The CA's key is not kept: to add a name, issue a new set.
    """
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    if not hostnames:
        raise ZenohAccessError("a router TLS certificate needs at least one host name")
    now = datetime.datetime.now(datetime.UTC)
    until = now + datetime.timedelta(days=lifetime_days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "mindcavs zenoh CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .sign(ca_key, hashes.SHA256()))
    files = tls_files(folder)
    files.ca_file.parent.mkdir(parents=True, exist_ok=True)
    files.ca_file.write_bytes(ca.public_bytes(serialization.Encoding.PEM))

    def issue(names: Sequence[str], where: RouterTls) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0])]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(h) for h in names]), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .sign(ca_key, hashes.SHA256()))
        where.cert_file.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(where.key_file, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                         serialization.NoEncryption()).decode("ascii"))

    issue(hostnames, files)
    for r in regions:
        issue(region_router_tls_hosts(hostnames, r), tls_files(folder, r))
    return files


def password_file(folder: Path, subject: str) -> Path:
    return folder / PARTICIPANTS / f"{subject}{PASSWORD_SUFFIX}"


def _write_private(path: Path, text: str) -> None:
    """Create (or replace) a file readable by its owner only, never world-readable even for a moment."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def issue_zenoh_access(
    folder: Path, participants: Iterable[tuple[str, Role | str]], *, region: str = "local",
    listen: Sequence[str] = DEFAULT_ROUTER_LISTEN, users_file_path: str | None = None, rest_http_port: str = "",
    tls_hostnames: Sequence[str] = (), mec_regions: Sequence[str] = (), region_routers: bool = False,
) -> Path:
    """A fresh password for every participant (and the operator), the router's users file and config.

    Writes participants/<id>.zenoh-password (0600), zenoh-users.txt (0600) and zenoh-router.json5; returns the
    config's path. `users_file_path` is where the router will find zenoh-users.txt when that is not this
    folder (a container mounting it elsewhere); by default the folder's absolute path.
    """
    wanted = [(s, r) for s, r in participants if r is not Role.ROOT]
    if OPERATOR_ID not in {s for s, _ in wanted}:
        wanted.append((OPERATOR_ID, OPERATOR_ROLE))
    linked = list(mec_regions[1:]) if region_routers else []  # the first region's arbiter is on the road's router
    wanted += [(region_router_id(r), REGION_ROUTER_ROLE) for r in linked]
    lines = []
    for subject, _ in wanted:
        if ":" in subject or not subject.strip():
            raise ZenohAccessError(f"participant id {subject!r} cannot be a Zenoh username (no ':' allowed)")
        password = secrets.token_urlsafe(24)
        _write_private(password_file(folder, subject), password + "\n")
        lines.append(f"{subject}:{password}\n")
    _write_private(folder / ZENOH_USERS, "".join(lines))
    users = users_file_path or str((folder / ZENOH_USERS).resolve())
    tls = issue_router_tls(folder, tls_hostnames, regions=linked) if tls_hostnames else None
    if tls is not None:
        tls = RouterTls(tls.ca_file.resolve(), tls.cert_file.resolve(), tls.key_file.resolve())
    config = router_config(Path(users), wanted, Keys(region), listen, rest_http_port, tls, mec_regions)
    path = folder / ZENOH_ROUTER_CONFIG
    path.write_text("// Generated by `mindcavs keys init`: the router's users and default-deny access control.\n"
                    + json.dumps(config, indent=2) + "\n", encoding="utf-8")
    for r in linked:
        # Its clients log in with the same users file; what crosses the link is checked by the road's router
        # against `router-<region>`'s rights. No access rules of its own: its link to the road's router is not
        # a login it could match (see docs/regions.md).
        regional: dict[str, Any] = {
            "mode": "router",
            "listen": {"endpoints": list(listen)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"dictionary_file": users, "user": region_router_id(r),
                                              "password": read_password(password_file(folder, region_router_id(r)))}}},
        }
        if rest_http_port:
            regional["plugins"] = {"rest": {"__required__": True, "http_port": rest_http_port}}
        if tls is not None:
            # Its own certificate to listen with; the CA to check the road's router with when it links there.
            own = tls_files(folder, r)
            regional["transport"]["link"] = {"tls": {"listen_certificate": str(own.cert_file.resolve()),
                                                     "listen_private_key": str(own.key_file.resolve()),
                                                     "root_ca_certificate": str(tls.ca_file)}}
        _write_private(folder / region_router_config_name(r),
                       f"// Generated by `mindcavs keys init`: the router of region {r}, linked to the road's.\n"
                       + json.dumps(regional, indent=2) + "\n")
    return path


def read_password(path: str | Path) -> str:
    """The password in a password file (first line); ZenohAccessError naming the file when unusable."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ZenohAccessError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise ZenohAccessError(f"{path} holds no password")
    return password
