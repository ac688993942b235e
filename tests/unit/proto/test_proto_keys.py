"""Proto: key-expression builders and settings validation."""

from __future__ import annotations

import pytest
from mindcavs_proto import Keys, last_chunk
from mindcavs_proto.settings import ZenohSettings, load_settings


def test_keys_put_variable_chunks_last_and_wildcards_match():
    keys = Keys("r1")
    assert keys.bsm("V1") == "mindcavs/@v1/r1/bsm/V1"
    assert keys.arbiter_request_all() == "mindcavs/@v1/r1/arbiter/request/*"
    assert last_chunk(keys.control("V7")) == "V7"
    assert keys.alive("vehicle-agent", "V1") == "mindcavs/@v1/r1/alive/vehicle-agent/V1"


def test_keys_match_with_zenoh_semantics():
    import zenoh

    keys = Keys()
    assert zenoh.KeyExpr(keys.arbiter_request_all()).intersects(zenoh.KeyExpr(keys.arbiter_request("V1")))
    assert not zenoh.KeyExpr(keys.control_all()).intersects(zenoh.KeyExpr(keys.bsm("V1")))
    assert zenoh.KeyExpr(keys.alive_all()).includes(zenoh.KeyExpr(keys.alive("mec-arbiter", "mec-1")))


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "sp ace"])
def test_bad_chunks_are_refused(bad):
    with pytest.raises(ValueError):
        Keys().bsm(bad)


def test_unknown_service_is_refused():
    with pytest.raises(ValueError, match="unknown service"):
        Keys().alive("toaster", "main")


def test_bad_setting_exits_2_naming_the_env_variable(monkeypatch, capsys):
    class DemoSettings(ZenohSettings):
        model_config = {"env_prefix": "DEMO_"}

    monkeypatch.setenv("DEMO_ZENOH_MODE", "satellite")
    with pytest.raises(SystemExit) as exc:
        load_settings(DemoSettings, "demo")
    assert exc.value.code == 2
    assert "DEMO_ZENOH_MODE" in capsys.readouterr().err


def test_endpoints_are_split():
    s = ZenohSettings(zenoh_connect="tcp/127.0.0.1:1, tcp/127.0.0.1:2")
    assert s.connect_endpoints == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
