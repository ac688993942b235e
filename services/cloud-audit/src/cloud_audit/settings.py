"""Settings of the cloud-audit service, read once at start from `AUDIT_*` environment variables."""

from __future__ import annotations

import logging

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, SecretStr, field_validator
from pydantic_settings import SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from .auth import Scope, TokenFormatError, parse_tokens

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


class AuditSettings(ZenohSettings):
    """Where to store audit records, where to serve the API, and how to batch writes.

    The Zenoh fields come from `ZenohSettings` and take this prefix too (`AUDIT_ZENOH_CONNECT`, `AUDIT_REGION`).
    """

    model_config = SettingsConfigDict(env_prefix="AUDIT_")

    database_url: str = Field(
        default="sqlite:///audit.sqlite",
        description="SQLAlchemy URL of the audit store: sqlite:///PATH or postgresql+psycopg://USER@HOST:PORT/DB",
    )
    api_host: str = Field(default="127.0.0.1", description="Interface the HTTP API binds to (0.0.0.0 in containers)")
    api_port: int = Field(default=8088, ge=1, le=65535, description="TCP port of the HTTP API")
    # Group commit: each transaction waits for one fsync (~4-5 ms here), so a larger cap pays it over more
    # records under load; at low rates a batch is written when its oldest item is flush_interval_s old.
    batch_size: int = Field(
        default=500,
        ge=1,
        le=10_000,
        description="Most items (records, manifests, results, frames) written in one transaction",
    )
    flush_interval_s: float = Field(
        default=0.2, gt=0, le=60, description="Longest time a received record waits before it is written [s]"
    )
    log_level: str = Field(default="INFO", description="Logging level: DEBUG, INFO, WARNING or ERROR")
    api_tokens: SecretStr = Field(
        default=SecretStr(""),
        description="Comma-separated token:scope pairs (scopes read, admin; admin implies read). "
        "Empty: reading is open and admin routes (replay) are disabled",
    )
    api_open_reads: bool = Field(
        default=True,
        description="Without AUDIT_API_TOKENS: true = reading is open (local use on loopback), false = every route "
        "answers 401 (compose sets false: a published API never serves open reads)",
    )
    auto_migrate: bool = Field(
        default=True,
        description="Migrate the database schema to the newest revision at start (else run `cloud-audit migrate`)",
    )
    ack_interval_s: float = Field(
        default=1.0, gt=0, le=3600, description="Period of the AuditAck re-publication of every MEC's chain [s]"
    )
    replay_timeout_s: float = Field(
        default=2.0, gt=0, le=60, description="Wait for the arbiter's answer to one replay query [s]"
    )
    verify_workers: int | None = Field(
        default=None, ge=0, le=64,
        description="Processes that verify a long run in parallel, started at its first verification "
        "(unset: one per CPU, up to 4; 0 or 1: verify in the service's process)",
    )

    @field_validator("database_url")
    @classmethod
    def _parsable_url(cls, value: str) -> str:
        # Only the syntax is checked here (exit 2 via load_settings); reachability is checked when the store opens.
        try:
            make_url(value)
        except ArgumentError:
            raise ValueError("must be a URL like sqlite:///audit.sqlite or postgresql+psycopg://user@host/db") from None
        return value

    @field_validator("api_tokens")
    @classmethod
    def _token_pairs(cls, value: SecretStr) -> SecretStr:
        try:
            parse_tokens(value.get_secret_value())
        except TokenFormatError as exc:
            raise ValueError(str(exc)) from None  # names the entry, never the token
        return value

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        level = value.upper()
        if level not in LOG_LEVELS:
            raise ValueError(f"must be one of {', '.join(LOG_LEVELS)}")
        return level

    @property
    def tokens(self) -> dict[str, Scope]:
        """The configured tokens and their scopes."""
        return parse_tokens(self.api_tokens.get_secret_value())

    @property
    def log_level_number(self) -> int:
        """The `logging` level number of `log_level`."""
        return logging.getLevelNamesMapping()[self.log_level]
