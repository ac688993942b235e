"""compose.yaml checked without a container engine: against the stack spec, the settings models and the repo."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
import yaml

from mindcavs import stackspec

from . import composecheck

ROOT = composecheck.ROOT
TEXT = composecheck.COMPOSE.read_text(encoding="utf-8")
NEEDS_DOCKER_COMPOSE = pytest.mark.skipif(
    composecheck.docker_compose() is None,
    reason="docker-compose is not installed (Debian: apt-get install -y docker-compose); it validates without a daemon",
)
CUSTOM = {"SCENARIO": "S1", "MODE": "ia", "RUNS": "3", "SEED": "7", "RESUME": "true"}


def test_compose_agrees_with_the_stack_spec_the_settings_models_and_the_repository():
    assert composecheck.check_compose(composecheck.load_compose()) == []


def test_no_variables_runs_s2_in_mind_mode_once_into_runs():
    conductor = composecheck.load_compose({})["services"]["sim-conductor"]
    env = conductor["environment"]
    assert (env["CONDUCTOR_SCENARIO"], env["CONDUCTOR_MODE"], env["CONDUCTOR_RUNS"], env["CONDUCTOR_SEED"]) == (
        "S2", "mind", "1", "0")
    assert "./runs:/runs" in conductor["volumes"] and env["CONDUCTOR_OUT_DIR"] == "/runs"


@pytest.mark.parametrize("env", [CUSTOM, {"SCENARIO": "S3"}, {"MODE": "ia", "SEED": "3"}])
def test_variables_choose_the_experiment_and_the_file_still_agrees(env):
    model = composecheck.load_compose(env)
    assert composecheck.check_compose(model, env=env) == []
    got = model["services"]["sim-conductor"]["environment"]
    for var, setting in (("SCENARIO", "SCENARIO"), ("MODE", "MODE"), ("RUNS", "RUNS"), ("SEED", "SEED"),
                         ("RESUME", "RESUME")):
        if var in env:
            assert got[f"CONDUCTOR_{setting}"] == env[var]


def test_every_interpolated_variable_is_a_documented_compose_variable_with_the_same_default():
    names = {v.name for v in stackspec.COMPOSE_VARIABLES}
    assert composecheck.variables_used(TEXT) == names
    defaults = dict(re.findall(r"\$\{([A-Z_][A-Z0-9_]*):-([^}]*)\}", TEXT))
    assert defaults == {v.name: v.default for v in stackspec.COMPOSE_VARIABLES}


def test_env_example_documents_every_variable_with_its_default():
    text = (ROOT / ".env.example").read_text(encoding="utf-8")
    pairs = dict(re.findall(r"^([A-Z_][A-Z0-9_]*)=(.*)$", text, re.M))
    assert pairs == {v.name: v.default for v in stackspec.COMPOSE_VARIABLES}
    for block in text.split("\n\n"):  # every group of assignments is explained by a comment
        lines = block.strip().splitlines()
        if any(re.match(r"^[A-Z_]+=", line) for line in lines):
            assert any(line.startswith("#") for line in lines), block


# ---- a wrong compose.yaml must fail ---------------------------------------------------------------------------

FAULTS = [
    ("typo in a setting name", "AGENT_VEHICLE_ID: V2", "AGENT_VEHICLEID: V2",
     "AGENT_VEHICLEID is not a setting of vehicle_agent.settings:AgentSettings"),
    ("typo in a conductor setting", "CONDUCTOR_SEED:", "CONDUCTOR_SEEDS:", "CONDUCTOR_SEEDS is not a setting"),
    ("setting of another service", "ARBITER_MEC_ID: mec-1", "AUDIT_MEC_ID: mec-1", "AUDIT_MEC_ID is not a setting"),
    ("value the model rejects", "ARBITER_MEC_ID: mec-1", "ARBITER_MEC_ID: mec/1", "ARBITER_MEC_ID"),
    ("value that differs from the launcher", "AGENT_VEHICLE_ID: V2", "AGENT_VEHICLE_ID: V9",
     "environment differs from the stack spec"),
    ("command that is no console script", 'command: ["cloud-audit"]', 'command: ["cloud-audt"]',
     "is not an installed console script"),
    ("router config keys-init does not write", '["-c", "/keys/zenoh-router.json5"]', '["-c", "/keys/router.json5"]',
     "is not the one keys-init writes"),
    ("router that does not wait for keys-init", "keys-init:\n        condition: service_healthy",
     "keys-init:\n        condition: service_started", "must wait for keys-init"),
    ("router that waits for keys-init to exit (compose v1 would stop the stack)",
     "keys-init:\n        condition: service_healthy", "keys-init:\n        condition: service_completed_successfully",
     "must wait for keys-init"),
    ("keys-init that exits once its key set is written",
     '    entrypoint: ["sh", "-c", "\\"$$@\\" && touch /keys/.ready && exec sleep infinity", "keys-init"]\n', "",
     "must run its command"),
    ("keys-init healthy before its key set is complete", 'test: ["CMD", "test", "-f", "/keys/.ready"]',
     'test: ["CMD", "true"]', "healthcheck"),
    ("agent without the key volume", "      AGENT_VEHICLE_ID: V2\n      AGENT_KEY_FILE: /keys/participants/V2.key.pem\n"
     "      AGENT_CERT_FILE: /keys/participants/V2.cert.json\n      AGENT_ZENOH_USERNAME: V2\n"
     "      AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V2.zenoh-password\n    volumes:\n      - *keys\n",
     "      AGENT_VEHICLE_ID: V2\n      AGENT_KEY_FILE: /keys/participants/V2.key.pem\n"
     "      AGENT_CERT_FILE: /keys/participants/V2.cert.json\n      AGENT_ZENOH_USERNAME: V2\n"
     "      AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V2.zenoh-password\n", "does not mount the key volume"),
    ("login whose password keys-init does not write", "AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V1.zenoh-password",
     "AGENT_ZENOH_PASSWORD_FILE: /keys/participants/V1.password", "cannot read"),
    ("keys-init that writes no router config", '"keys", "init", "/keys",', '"keys", "init",', "keys-init"),
    ("router image of another zenoh", "eclipse/zenoh:1.10.2", "eclipse/zenoh:1.9.0", "the installed eclipse-zenoh"),
    ("missing agent", "  vehicle-agent-v2:\n", "  vehicle-agent-v3:\n", "!= stack + infra"),
    ("healthcheck of the wrong instance", '"vehicle-agent", "--instance", "V2"', '"vehicle-agent", "--instance", "V3"',
     "healthcheck"),
    ("start order that does not wait for health", "      mec-arbiter:\n        condition: service_healthy",
     "      mec-arbiter:\n        condition: service_started", "must wait for service_healthy"),
    ("restart policy unlike the launcher", "restart: on-failure:3", 'restart: "no"', "restart"),
    ("API port not published", '"${API_PORT:-8088}:8088"', '"${API_PORT:-8088}:8089"', "is not published"),
    ("unknown variable on an image", "POSTGRES_DB: mindcavs", "POSTGRES_DBNAME: mindcavs",
     "POSTGRES_DBNAME is not a documented compose-only variable"),
]


@pytest.mark.parametrize(("what", "old", "new", "expected"), FAULTS, ids=[f[0] for f in FAULTS])
def test_an_injected_fault_is_caught(what, old, new, expected):
    assert old in TEXT, f"fault {what!r} no longer applies to compose.yaml"
    problems = composecheck.check_compose(composecheck.parse_compose(TEXT.replace(old, new, 1)))
    assert any(expected in p for p in problems), problems


def _generated_router_config(tmp_path):
    command = composecheck.load_compose()["services"]["keys-init"]["command"]
    folder = composecheck.generated_key_set(command, tmp_path / "keys")
    path = folder / "zenoh-router.json5"
    assert composecheck.check_router_config(path) == []
    return path


def test_router_config_with_multicast_scouting_is_caught(tmp_path):
    path = _generated_router_config(tmp_path)
    config = path.read_text(encoding="utf-8")
    bad = config.replace('"enabled": false', '"enabled": true')
    assert bad != config
    path.write_text(bad, encoding="utf-8")
    problems = composecheck.check_router_config(path)
    assert any("multicast" in p for p in problems), problems


def test_router_config_with_an_unknown_key_is_caught(tmp_path):
    path = _generated_router_config(tmp_path)
    path.write_text(path.read_text(encoding="utf-8").replace('"scouting":', '"scoutng":'), encoding="utf-8")
    problems = composecheck.check_router_config(path)
    assert any("not a valid Zenoh config" in p for p in problems), problems


def test_router_config_without_access_control_or_rest_plugin_is_caught(tmp_path):
    path = _generated_router_config(tmp_path)
    config = path.read_text(encoding="utf-8")
    path.write_text(config.replace('"default_permission": "deny"', '"default_permission": "allow"')
                    .replace('"http_port": "127.0.0.1:8000"', '"http_port": "0.0.0.0:8000"'), encoding="utf-8")
    problems = composecheck.check_router_config(path)
    assert any("default deny" in p for p in problems) and any("REST plugin" in p for p in problems), problems


def test_interpolation_follows_compose_rules():
    env = {"SET": "x", "EMPTY": ""}
    cases = {"${SET}": "x", "${UNSET}": "", "${EMPTY:-d}": "d", "${EMPTY-d}": "", "${UNSET-d}": "d",
             "${SET:-d}": "x", "$$SET": "$SET", "$SET/y": "x/y", "${SET:+alt}": "alt", "${EMPTY:+alt}": ""}
    for text, want in cases.items():
        assert composecheck.interpolate(text, env) == want, text
    with pytest.raises(ValueError):
        composecheck.interpolate("${UNSET:?needed}", env)


# ---- docker-compose itself (validates without a daemon) -------------------------------------------------------


@NEEDS_DOCKER_COMPOSE
@pytest.mark.parametrize("env", [{}, CUSTOM], ids=["defaults", "custom"])
def test_docker_compose_accepts_the_file_and_resolves_it_as_our_reader_does(env):
    proc = composecheck.docker_compose_config(composecheck.COMPOSE, env=env)
    assert proc.returncode == 0, proc.stderr
    theirs = yaml.safe_load(proc.stdout)["services"]
    ours = composecheck.load_compose(env)["services"]
    assert set(theirs) == set(ours)
    for name, svc in ours.items():
        t = composecheck._normalize(theirs[name])
        for key in ("environment", "command", "image", "user", "profiles", "restart"):
            assert t.get(key) == svc.get(key), (name, key)
        assert {d: c["condition"] for d, c in t["depends_on"].items()} == {
            d: c["condition"] for d, c in svc["depends_on"].items()}, name
        assert (t.get("healthcheck") or {}).get("test") == (svc.get("healthcheck") or {}).get("test"), name


@NEEDS_DOCKER_COMPOSE
def test_env_example_values_are_the_defaults():
    with_file = composecheck.docker_compose_config(composecheck.COMPOSE, env={})
    env = dict(re.findall(r"^([A-Z_][A-Z0-9_]*)=(.*)$", (ROOT / ".env.example").read_text(), re.M))
    with_env = composecheck.docker_compose_config(composecheck.COMPOSE, env=env)
    assert with_file.returncode == with_env.returncode == 0
    assert yaml.safe_load(with_file.stdout) == yaml.safe_load(with_env.stdout)


@NEEDS_DOCKER_COMPOSE
def test_docker_compose_alone_accepts_a_misspelt_setting_which_is_why_check_compose_exists(tmp_path):
    bad = tmp_path / "compose.yaml"
    bad.write_text(TEXT.replace("AGENT_VEHICLE_ID: V2", "AGENT_VEHICLEID: V2"), encoding="utf-8")
    assert composecheck.docker_compose_config(bad, cwd=tmp_path).returncode == 0
    assert composecheck.check_compose(composecheck.load_compose(path=bad)) != []


@NEEDS_DOCKER_COMPOSE
def test_docker_compose_rejects_a_broken_file(tmp_path):
    bad = tmp_path / "compose.yaml"
    bad.write_text(TEXT.replace("    depends_on: *after-router\n", "    depends_on: 7\n", 1), encoding="utf-8")
    assert composecheck.docker_compose_config(bad, cwd=tmp_path).returncode != 0


SCENARIO_3 = """\
name = "S1X"
description = "S1 with a third vehicle V3 behind in Lane 3"
timeout_s = 60.0

[road]
lanes_count = 4
lane_width_m = 4.0
length_m = 1500.0
speed_limit_mps = 13.8889

[[vehicles]]
vehicle_id = "V1"
lane = 1
x_m = 56.0
speed_mps = 11.1111
goal = "move to the rightmost lane"

[[vehicles]]
vehicle_id = "V2"
lane = 2
x_m = 50.0
speed_mps = 11.1111
goal = "keep lane"

[[vehicles]]
vehicle_id = "V3"
lane = 3
x_m = 30.0
speed_mps = 11.1111
goal = "keep lane"
"""


@NEEDS_DOCKER_COMPOSE
def test_override_adds_one_agent_per_further_vehicle_and_docker_compose_merges_it(tmp_path):
    scenario = tmp_path / "S1X.toml"
    scenario.write_text(SCENARIO_3, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "mindcavs.stackspec", "compose-override", str(scenario)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    override = tmp_path / "compose.override.yaml"
    override.write_text(proc.stdout, encoding="utf-8")
    merged = composecheck.docker_compose_config(composecheck.COMPOSE, override, env={})
    assert merged.returncode == 0, merged.stderr
    services = yaml.safe_load(merged.stdout)["services"]
    v1, v3 = (composecheck._normalize(services[n]) for n in ("vehicle-agent-v1", "vehicle-agent-v3"))
    assert v3["command"] == v1["command"] == ["vehicle-agent"]
    assert v3["environment"] == {k: v.replace("V1", "V3") for k, v in v1["environment"].items()}
    assert v3["healthcheck"]["test"][-11:] == ["V3", "--region", "local", "--connect", "tls/zenoh:7447",
                                               "--zenoh-user", "V3", "--zenoh-password-file",
                                               "/keys/participants/V3.zenoh-password", "--tls-root-ca",
                                               "/keys/tls/ca.pem"]
    assert v3["volumes"] == v1["volumes"]
    keys_init = composecheck._normalize(services["keys-init"])
    assert keys_init["command"][-6:-4] == ["--scenario", "/scenarios/S1X.toml"]
    assert f"{scenario}:/scenarios/S1X.toml:ro" in keys_init["volumes"]
    assert v3["depends_on"] == v1["depends_on"]
    conductor = composecheck._normalize(services["sim-conductor"])
    assert set(conductor["depends_on"]) == {"cloud-audit", "mec-arbiter", "vehicle-agent-v1", "vehicle-agent-v2",
                                            "vehicle-agent-v3"}
    assert conductor["environment"]["CONDUCTOR_SCENARIO"] == "/scenarios/S1X.toml"
    assert f"{scenario}:/scenarios/S1X.toml:ro" in conductor["volumes"]
    agent_settings = composecheck.setting_names(stackspec.SERVICE_TYPES["vehicle-agent"].settings_model)
    assert set(v3["environment"]) <= agent_settings


def test_the_published_audit_api_serves_no_open_reads_by_default():
    audit = composecheck.load_compose({})["services"]["cloud-audit"]
    env = audit["environment"]
    assert env["AUDIT_API_OPEN_READS"] == "false" and env["AUDIT_API_TOKENS"] == ""
    from cloud_audit.settings import AuditSettings

    settings = AuditSettings(api_tokens=env["AUDIT_API_TOKENS"], api_open_reads=env["AUDIT_API_OPEN_READS"])
    assert not settings.tokens and settings.api_open_reads is False
    with_token = composecheck.load_compose({"API_TOKENS": "s3cret:read"})["services"]["cloud-audit"]["environment"]
    assert with_token["AUDIT_API_TOKENS"] == "s3cret:read"
