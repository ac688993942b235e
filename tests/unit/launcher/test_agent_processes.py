"""How the launcher spreads a fleet over vehicle-agent processes: the rule, the groups, their settings and tokens."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario

from mindcavs import launcher, stackspec
from mindcavs.traffic import TrafficParams, generate


def _parse_pids():
    """tests/e2e/_helpers.parse_pids (tests run in importlib mode: helpers are loaded by path)."""
    path = Path(__file__).resolve().parents[2] / "e2e" / "_helpers.py"
    spec = importlib.util.spec_from_file_location("e2e_helpers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.parse_pids


def _experiment(spec, ref="fleet.toml"):
    return stackspec.Experiment(ref, spec, "ia", 1, 0)


@pytest.mark.parametrize(("vehicles", "cpus", "expected"), [
    (1, 2, 1), (6, 2, 1), (8, 64, 1), (8, 1, 1),  # small fleets (S1-S4): one process per vehicle
    (9, 2, 3), (12, 2, 3), (24, 2, 6), (48, 2, 12), (100, 2, 25), (100, 8, 7), (9, 64, 1),
])
def test_the_default_is_one_per_process_up_to_8_vehicles_then_about_two_processes_per_cpu(vehicles, cpus, expected):
    assert stackspec.default_vehicles_per_process(vehicles, cpus) == expected


@pytest.mark.parametrize("scenario", ["S1", "S2", "S3", "S4"])
def test_built_in_scenarios_keep_one_process_per_vehicle(tmp_path, scenario):
    spec = load_scenario(scenario)
    plan = launcher.plan_launch([launcher.Experiment(scenario, spec, "mind", 1, 0)], tmp_path, security=False)
    agents = [s for s in plan.services if "vehicle_agent" in s.argv]
    assert [s.name for s in agents] == [f"vehicle-agent-{v}" for v in sorted(spec.connected_vehicle_ids)]
    assert all("AGENT_VEHICLES" not in s.env for s in agents)


def test_groups_are_consecutive_vehicles_in_natural_order():
    ids = [f"V{i}" for i in range(1, 11)]
    assert stackspec.agent_groups(sorted(ids), 4) == [("V1", "V2", "V3", "V4"), ("V5", "V6", "V7", "V8"),
                                                       ("V9", "V10")]


def test_a_grouped_fleet_has_every_vehicle_once_with_its_own_token_and_keys_from_the_key_set(tmp_path):
    spec = generate(TrafficParams(vehicles=12, lanes=4, seed=3))
    plan = launcher.plan_launch([launcher.Experiment("fleet.toml", spec, "ia", 1, 0)], tmp_path,
                                vehicles_per_process=4)
    agents = [s for s in plan.services if "vehicle_agent" in s.argv]
    assert [s.name for s in agents] == ["vehicle-agents-1", "vehicle-agents-2", "vehicle-agents-3"]
    hosted = [s.env["AGENT_VEHICLES"].split(",") for s in agents]
    assert [v for group in hosted for v in group] == [f"V{i}" for i in range(1, 13)]
    keys_dir = agents[0].env["AGENT_KEYS_DIR"]
    assert all(s.env["AGENT_KEYS_DIR"] == keys_dir for s in agents)
    assert all(not any(k in s.env for k in ("AGENT_VEHICLE_ID", "AGENT_KEY_FILE", "AGENT_CERT_FILE",
                                            "AGENT_TRUST_BUNDLE", "AGENT_ZENOH_USERNAME")) for s in agents)
    # the router has access control: every hosted vehicle logs in as itself
    assert all(s.env["AGENT_ZENOH_LOGIN_PER_VEHICLE"] == "true" for s in agents)
    for group in hosted:  # each hosted vehicle's key is in the folder its process reads
        for vehicle_id in group:
            assert (Path(keys_dir) / "participants" / f"{vehicle_id}.key.pem").is_file()
    # the conductor starts only once every vehicle's own token is up
    assert {("vehicle-agent", f"V{i}") for i in range(1, 13)} <= set(plan.waits_for)
    assert dict(plan.agent_processes)["vehicle-agents-3"] == ("V9", "V10", "V11", "V12")
    # the launcher's printed list `name=pid, ...` still parses (the e2e tests find processes by name)
    listing = "processes: " + ", ".join(f"{s.name}={1000 + i}" for i, s in enumerate(plan.services))
    assert set(_parse_pids()(listing + " All services alive")) == {s.name for s in plan.services}


def test_one_per_process_is_exactly_todays_layout(tmp_path):
    spec = generate(TrafficParams(vehicles=12, lanes=4, seed=3))
    site = stackspec.local_site(tmp_path, router_port=17021, api_port=18021)
    default = stackspec.build_stack([_experiment(spec)], site)
    explicit = stackspec.build_stack([_experiment(spec)], site, vehicles_per_process=1)
    assert default == explicit
    assert [s.env["AGENT_VEHICLE_ID"] for s in default.services if s.type and s.type.service == "vehicle-agent"] \
        == sorted(spec.connected_vehicle_ids)


def test_a_bad_vehicles_per_process_is_a_launch_error(tmp_path):
    spec = load_scenario("S2")
    with pytest.raises(launcher.LaunchError, match="at least 1"):
        launcher.plan_launch([launcher.Experiment("S2", spec, "mind", 1, 0)], tmp_path, security=False,
                             vehicles_per_process=0)


def test_an_open_router_keeps_one_session_per_agent_process(tmp_path):
    spec = generate(TrafficParams(vehicles=12, lanes=4, seed=3))
    plan = launcher.plan_launch([launcher.Experiment("fleet.toml", spec, "ia", 1, 0)], tmp_path,
                                vehicles_per_process=4, zenoh_access=False)
    agents = [s for s in plan.services if "vehicle_agent" in s.argv]
    assert agents and all("AGENT_ZENOH_LOGIN_PER_VEHICLE" not in s.env and "AGENT_KEYS_DIR" in s.env for s in agents)
