"""Unit tests of the cloud-audit settings: defaults, AUDIT_ environment names, and refusal of bad values."""

from __future__ import annotations

import logging

import pytest
from cloud_audit.settings import AuditSettings
from mindcavs_proto.settings import load_settings


def test_defaults() -> None:
    s = AuditSettings()
    assert (s.database_url, s.api_host, s.api_port) == ("sqlite:///audit.sqlite", "127.0.0.1", 8088)
    assert (s.batch_size, s.flush_interval_s, s.log_level_number) == (500, 0.2, logging.INFO)
    assert (s.tokens, s.auto_migrate, s.ack_interval_s, s.replay_timeout_s) == ({}, True, 1.0, 2.0)


def test_tokens_come_from_audit_api_tokens_and_stay_out_of_the_repr(monkeypatch) -> None:
    monkeypatch.setenv("AUDIT_API_TOKENS", "s3cret-r:read,s3cret-a:admin")
    s = AuditSettings()
    assert s.tokens == {"s3cret-r": "read", "s3cret-a": "admin"}
    assert "s3cret" not in repr(s)


def test_every_field_has_a_description() -> None:
    assert all(field.description for field in AuditSettings.model_fields.values())


def test_environment_uses_the_audit_prefix_for_own_and_zenoh_fields(monkeypatch) -> None:
    monkeypatch.setenv("AUDIT_DATABASE_URL", "postgresql+psycopg://postgres@db/audit")
    monkeypatch.setenv("AUDIT_API_PORT", "9000")
    monkeypatch.setenv("AUDIT_ZENOH_CONNECT", "tcp/10.0.0.1:7447")
    monkeypatch.setenv("AUDIT_REGION", "north")
    monkeypatch.setenv("AUDIT_LOG_LEVEL", "debug")
    monkeypatch.setenv("ZENOH_CONNECT", "tcp/ignored:1")  # unprefixed names belong to nobody

    s = AuditSettings()

    assert (s.database_url, s.api_port, s.region, s.log_level) == (
        "postgresql+psycopg://postgres@db/audit",
        9000,
        "north",
        "DEBUG",
    )
    assert s.connect_endpoints == ["tcp/10.0.0.1:7447"]


@pytest.mark.parametrize(
    ("env", "value"),
    [
        ("AUDIT_API_PORT", "70000"),
        ("AUDIT_BATCH_SIZE", "0"),
        ("AUDIT_FLUSH_INTERVAL_S", "-1"),
        ("AUDIT_DATABASE_URL", "not a url"),
        ("AUDIT_ZENOH_CONNECT", "localhost"),
        ("AUDIT_LOG_LEVEL", "chatty"),
        ("AUDIT_API_TOKENS", "s3cret:root"),
        ("AUDIT_ACK_INTERVAL_S", "0"),
        ("AUDIT_REPLAY_TIMEOUT_S", "-2"),
        ("AUDIT_AUTO_MIGRATE", "perhaps"),
    ],
)
def test_a_bad_value_exits_2_naming_the_setting(monkeypatch, capsys, env: str, value: str) -> None:
    monkeypatch.setenv(env, value)
    with pytest.raises(SystemExit) as info:
        load_settings(AuditSettings, "cloud-audit")
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert env in err and "s3cret" not in err
