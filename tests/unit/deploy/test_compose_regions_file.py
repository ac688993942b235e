"""compose.regions.yaml (two MEC regions, the second behind its own router) checked without a container engine."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from mindcavs_proto import load_scenario
from mindcavs_proto.zenoh_access import ZENOH_ROUTER_CONFIG

from mindcavs import stackspec

from . import composecheck

ROOT = composecheck.ROOT
SCENARIO = "scenarios/two-regions.toml"
REGIONS = ROOT / "compose.regions.yaml"
OFFLINE = ROOT / "deploy" / "offline" / "compose.override.yaml"
OFFLINE_REGIONS = ROOT / "deploy" / "offline" / "compose.regions.override.yaml"
NEEDS_DOCKER_COMPOSE = pytest.mark.skipif(composecheck.docker_compose() is None,
                                          reason="docker-compose is not installed; it validates without a daemon")


def _regions() -> dict:
    return yaml.safe_load(REGIONS.read_text(encoding="utf-8"))


def _json5(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8").split("\n", 1)[1])


def test_the_regions_example_is_what_the_stack_spec_generates_for_its_scenario():
    spec = load_scenario(ROOT / SCENARIO)
    assert spec.regions is not None and len(spec.regions.names) == 2
    assert _regions() == stackspec.compose_override(SCENARIO, spec, region_routers=True)


def test_the_second_region_s_arbiter_reaches_the_road_only_through_its_own_router():
    services = _regions()["services"]
    r2 = services["mec-arbiter-r2"]
    assert r2["environment"]["ARBITER_ZENOH_CONNECT"] == "tls/zenoh-r2:7447"
    assert r2["environment"]["ARBITER_MEC_REGION"] == "r2" and r2["environment"]["ARBITER_MEC_ID"] == "mec-r2"
    assert list(r2["depends_on"]) == ["zenoh-r2"] and "tls/zenoh-r2:7447" in r2["healthcheck"]["test"]
    assert r2["volumes"][0].startswith("arbiter-state-r2:")  # its own machine: its own chain position
    router = services["zenoh-r2"]
    assert router["command"] == ["-c", "/keys/zenoh-router-r2.json5", "-e", "tls/zenoh:7447"]
    first = services["mec-arbiter"]  # compose.yaml's arbiter, on the road's router, given the first region
    assert first["environment"]["ARBITER_MEC_REGION"] == "r1" and first["environment"]["ARBITER_MEC_ID"] == "mec-r1"
    assert first["environment"]["ARBITER_ZENOH_CONNECT"] == stackspec.COMPOSE_ENDPOINT
    conductor = services["sim-conductor"]
    assert {"mec-arbiter", "mec-arbiter-r2"} <= set(conductor["depends_on"])
    assert conductor["environment"]["CONDUCTOR_SCENARIO"] == "/scenarios/two-regions.toml"


def test_keys_init_of_the_example_writes_every_file_its_services_read_and_settings_they_accept(tmp_path):
    services = _regions()["services"]
    command = [a.replace("/scenarios/two-regions.toml", str(ROOT / SCENARIO)) for a in services["keys-init"]["command"]]
    assert "--region-routers" in command and "S1" not in command  # no built-in scenario: they have one MEC
    key_set = composecheck.generated_key_set(command, tmp_path / "keys")
    compose = composecheck.load_compose({})["services"]
    for name, svc in services.items():
        values = [*svc.get("command", []), *svc.get("environment", {}).values(),
                  *svc.get("healthcheck", {}).get("test", [])]
        for value in values:
            if isinstance(value, str) and value.startswith(f"{stackspec.COMPOSE_KEYS_DIR}/"):
                assert Path(composecheck._in_key_set(value, key_set)).is_file(), (name, value)
        if name in ("keys-init", "sim-conductor", "zenoh-r2"):
            continue
        kind = "mec-arbiter" if name.startswith("mec-arbiter") else "vehicle-agent"
        env = {**compose.get(name, {}).get("environment", {}), **svc["environment"]}  # compose merges them
        assert composecheck._model_problems(name, stackspec.SERVICE_TYPES[kind].settings_model, env, key_set) == []
    # V1 and V2 (compose.yaml's agents) have keys as the scenario's vehicles do
    assert all((key_set / "participants" / f"V{i}.key.pem").is_file() for i in range(1, 7))
    road = _json5(key_set / ZENOH_ROUTER_CONFIG)
    assert "router-r2" in {s["id"] for s in road["access_control"]["subjects"]}
    regional = _json5(key_set / "zenoh-router-r2.json5")
    assert regional["listen"]["endpoints"] == [stackspec.COMPOSE_ROUTER_LISTEN]
    assert regional["transport"]["auth"]["usrpwd"]["user"] == "router-r2"
    tls = regional["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"].endswith("/tls/ca.pem") and tls["listen_certificate"].endswith("router-r2.pem")
    assert regional["plugins"]["rest"]["http_port"] == stackspec.ROUTER_REST  # its healthcheck asks it


def test_the_offline_override_builds_every_service_the_example_adds():
    services = _regions()["services"]
    added = set(services) - {"keys-init", "sim-conductor", "mec-arbiter"}
    offline = yaml.safe_load(OFFLINE_REGIONS.read_text(encoding="utf-8"))["services"]
    assert set(offline) == added
    for name in added:
        assert offline[name]["build"]["args"]["PIP_INDEX_OPTIONS"] == "--no-index", name
    command = offline["zenoh-r2"]["command"]
    assert command[:3] == ["python", "-m", "mindcavs.router"]
    flags = dict(zip(command[3::2], command[4::2], strict=True))
    assert flags == {"--listen": stackspec.COMPOSE_ROUTER_LISTEN, "--connect": services["zenoh-r2"]["command"][3],
                     "--config": services["zenoh-r2"]["command"][1]}


@NEEDS_DOCKER_COMPOSE
def test_docker_compose_merges_the_example_online_and_offline():
    online = composecheck.docker_compose_config(composecheck.COMPOSE, REGIONS, env={})
    assert online.returncode == 0, online.stderr
    merged = yaml.safe_load(online.stdout)["services"]
    assert merged["mec-arbiter"]["environment"]["ARBITER_MEC_REGION"] == "r1"
    assert merged["zenoh-r2"]["image"] == stackspec.ROUTER_IMAGE
    offline = composecheck.docker_compose_config(composecheck.COMPOSE, OFFLINE, REGIONS, OFFLINE_REGIONS,
                                                 env={"OFFLINE_PYTHON_BASE": "base:x", "OFFLINE_POSTGRES_BASE": "pg:x"})
    assert offline.returncode == 0, offline.stderr
    assert yaml.safe_load(offline.stdout)["services"]["zenoh-r2"]["image"] == stackspec.APP_IMAGE


def test_without_region_routers_every_region_s_arbiter_is_on_the_road_s_router(tmp_path):
    override = stackspec.compose_override(SCENARIO, load_scenario(ROOT / SCENARIO))
    services = override["services"]
    assert not any(name.startswith("zenoh") for name in services)
    r2 = services["mec-arbiter-r2"]
    assert r2["environment"]["ARBITER_ZENOH_CONNECT"] == stackspec.COMPOSE_ENDPOINT
    assert list(r2["depends_on"]) == ["zenoh"]
    command = [a.replace("/scenarios/two-regions.toml", str(ROOT / SCENARIO)) for a in services["keys-init"]["command"]]
    assert "--region-routers" not in command
    key_set = composecheck.generated_key_set(command, tmp_path / "keys")
    assert not list(key_set.glob("zenoh-router-*.json5")) and (key_set / "participants" / "mec-r2.key.pem").is_file()
    if composecheck.docker_compose() is not None:
        path = tmp_path / "compose.shared.yaml"
        path.write_text(yaml.safe_dump(override), encoding="utf-8")
        merged = composecheck.docker_compose_config(composecheck.COMPOSE, path, env={})
        assert merged.returncode == 0, merged.stderr
