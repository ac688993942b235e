"""Settings shared by every service: how to reach Zenoh and which region to speak in."""

from __future__ import annotations

import sys
from typing import TypeVar

from pydantic import Field, ValidationError, ValidationInfo, field_validator
from pydantic_settings import BaseSettings

S = TypeVar("S", bound=BaseSettings)


class ZenohSettings(BaseSettings):
    """Zenoh connection settings; each service subclasses this with its own env prefix.

    Clients connect to a router by explicit endpoints; multicast scouting stays off because it
    does not work in container networks and lets parallel test runs see each other.
    """

    zenoh_mode: str = Field(default="client", description="Zenoh session mode: client, peer or router")
    zenoh_connect: str = Field(
        default="tcp/127.0.0.1:7447", description="Comma-separated endpoints to connect to (the router)"
    )
    zenoh_listen: str = Field(default="", description="Comma-separated endpoints to listen on (routers, peers)")
    region: str = Field(default="local", description="Key-expression region (one MEC coverage area)")
    key_file: str = Field(default="", description="This participant's private key (PEM, P-256 or Ed25519; "
                          "`mindcavs keys init`); empty: it signs nothing")
    cert_file: str = Field(default="", description="This participant's certificate (JSON), issued with key_file")
    trust_bundle: str = Field(default="", description="The deployment's trust.json (root and certificates); empty: "
                              "signatures are not checked")
    trusted_roots: str = Field(default="", description="Comma-separated root.cert.json files of earlier key sets "
                               "whose signatures stay valid for verifying stored evidence (rotation)")
    zenoh_username: str = Field(default="", description="Zenoh usrpwd user this service logs in to the router as "
                                "(its participant id); empty: no login (an open router)")
    zenoh_tls_root_ca_file: str = Field(default="", description="CA certificate (PEM) this service verifies a "
                                        "tls/ router endpoint with (tls/ca.pem of `mindcavs keys init --tls-host`); "
                                        "empty: the system's roots")
    zenoh_password_file: str = Field(default="", validate_default=True, description="File holding that user's password "
                                     "(participants/<id>.zenoh-password of `mindcavs keys init`)")

    @field_validator("zenoh_mode")
    @classmethod
    def _known_mode(cls, value: str) -> str:
        if value not in ("client", "peer", "router"):
            raise ValueError("must be one of client, peer, router")
        return value

    @field_validator("zenoh_connect", "zenoh_listen")
    @classmethod
    def _endpoints(cls, value: str) -> str:
        for endpoint in filter(None, (e.strip() for e in value.split(","))):
            if "/" not in endpoint:
                raise ValueError(f"endpoint {endpoint!r} must look like tcp/HOST:PORT")
        return value

    @field_validator("zenoh_password_file")
    @classmethod
    def _readable_password(cls, value: str, info: ValidationInfo) -> str:
        """A login is a user and a readable password file, or neither; checked at start, not at first connect."""
        from .zenoh_access import ZenohAccessError, read_password  # security imports stay off the light paths

        username = info.data.get("zenoh_username", "")
        if bool(username) != bool(value):
            raise ValueError("zenoh_username and zenoh_password_file go together: set both or neither")
        if value:
            try:
                read_password(value)
            except ZenohAccessError as exc:
                raise ValueError(str(exc)) from None
        return value

    @field_validator("zenoh_tls_root_ca_file")
    @classmethod
    def _readable_ca(cls, value: str) -> str:
        if value:
            try:
                with open(value, "rb") as f:
                    f.read(1)
            except OSError as exc:
                raise ValueError(f"cannot read {value}: {exc.strerror}") from None
        return value

    @property
    def zenoh_password(self) -> str:
        """The login password (read from zenoh_password_file each time: a rotated file is picked up on restart)."""
        from .zenoh_access import read_password

        return read_password(self.zenoh_password_file) if self.zenoh_password_file else ""

    @property
    def connect_endpoints(self) -> list[str]:
        return [e.strip() for e in self.zenoh_connect.split(",") if e.strip()]

    @property
    def listen_endpoints(self) -> list[str]:
        return [e.strip() for e in self.zenoh_listen.split(",") if e.strip()]


def load_settings(settings_type: type[S], service: str, **overrides: object) -> S:
    """Read settings once at start; on a bad value exit with status 2 and a message naming the setting."""
    try:
        return settings_type(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        prefix = settings_type.model_config.get("env_prefix", "")
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"])
            if not field:  # a check across settings: its message names them
                sys.stderr.write(f"{service}: bad settings: {err['msg']}\n")
                continue
            sys.stderr.write(f"{service}: bad setting {prefix}{field.upper()} ({field}): {err['msg']}\n")
        raise SystemExit(2) from None
