"""Settings shared by every service: how to reach Zenoh and which region to speak in."""

from __future__ import annotations

import sys
from typing import TypeVar

from pydantic import Field, ValidationError, field_validator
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
            sys.stderr.write(f"{service}: bad setting {prefix}{field.upper()} ({field}): {err['msg']}\n")
        raise SystemExit(2) from None
