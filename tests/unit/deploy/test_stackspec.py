"""The stack spec is what the local launcher starts, and compose starts the same services with the same settings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario

from mindcavs import launcher, stackspec

from . import composecheck

EXPERIMENTS = {
    "S2 mind": [("S2", "mind", 1, 0)],
    "S1 ia x3": [("S1", "ia", 3, 5)],
    "evaluate-like": [("S1", "ia", 2, 0), ("S3", "mind", 2, 0)],
}


def _experiments(rows, cls):
    return [cls(ref, load_scenario(ref), mode, runs, seed) for ref, mode, runs, seed in rows]


def _key(spec):
    return spec.name, list(spec.argv), dict(spec.env), spec.restart, spec.max_restarts


@pytest.mark.parametrize("rows", EXPERIMENTS.values(), ids=EXPERIMENTS.keys())
@pytest.mark.parametrize("resume", [False, True])
def test_stackspec_plans_exactly_what_the_launcher_plans(tmp_path, rows, resume):
    plan = launcher.plan_launch(_experiments(rows, launcher.Experiment), tmp_path, router_port=17001, api_port=18001,
                                resume=resume, security=False)
    site = stackspec.local_site(tmp_path, router_port=17001, api_port=18001)
    stack = stackspec.build_stack(_experiments(rows, stackspec.Experiment), site, resume=resume)
    assert [_key(s) for s in plan.services] == [_key(s) for s in stack.process_specs()]
    assert [_key(s) for s in plan.conductors] == [_key(s) for s in stack.conductor_specs()]
    assert list(plan.waits_for) == list(stack.waits_for)
    assert (plan.endpoint, plan.api_url, plan.region) == (site.endpoint, site.api_url, stack.region)


def test_the_launcher_with_a_database_url_matches_too(tmp_path):
    url = "postgresql+psycopg://postgres@127.0.0.1:5432/x"
    plan = launcher.plan_launch(_experiments(EXPERIMENTS["S2 mind"], launcher.Experiment), tmp_path,
                                router_port=17002, api_port=18002, database_url=url, security=False)
    stack = stackspec.build_stack(_experiments(EXPERIMENTS["S2 mind"], stackspec.Experiment),
                                  stackspec.local_site(tmp_path, router_port=17002, api_port=18002, database_url=url))
    assert [_key(s) for s in plan.services] == [_key(s) for s in stack.process_specs()]


def test_the_launcher_with_a_key_set_matches_too(tmp_path):
    keys = tmp_path / "keys-given"
    experiments = _experiments(EXPERIMENTS["S2 mind"], launcher.Experiment)
    launcher.plan_launch(experiments, tmp_path / "first", router_port=17004, api_port=18004)  # makes a key set
    (made,) = (tmp_path / "first" / "keys").iterdir()
    made.rename(keys)
    plan = launcher.plan_launch(experiments, tmp_path, router_port=17004, api_port=18004, keys=keys)
    stack = stackspec.build_stack(_experiments(EXPERIMENTS["S2 mind"], stackspec.Experiment),
                                  stackspec.local_site(tmp_path, router_port=17004, api_port=18004, keys_dir=keys))
    assert [_key(s) for s in plan.services] == [_key(s) for s in stack.process_specs()]
    assert [_key(s) for s in plan.conductors] == [_key(s) for s in stack.conductor_specs()]


def _site_key(env_key: str, prefix: str) -> bool:
    return env_key[len(prefix):].lower() in stackspec.SITE_SETTINGS


@pytest.mark.parametrize("env", [{}, {"SCENARIO": "S1", "MODE": "ia", "RUNS": "4", "SEED": "9", "RESUME": "true"},
                                 {"SCENARIO": "S3"}], ids=["defaults", "S1-ia", "S3"])
def test_compose_and_the_launcher_start_the_same_services_with_the_same_settings(tmp_path, env):
    """Same services, same setting names; equal values except those that name where the stack runs."""
    values = {v.name: v.default for v in stackspec.COMPOSE_VARIABLES} | env
    rows = [(values["SCENARIO"], values["MODE"], int(values["RUNS"]), int(values["SEED"]))]
    # with the launch's identities and logins, as compose's keys-init gives them
    plan = launcher.plan_launch(_experiments(rows, launcher.Experiment), tmp_path, resume=values["RESUME"] == "true")
    compose = composecheck.load_compose(env)["services"]
    launched = {s.name: s for s in (*plan.services, *plan.conductors)}
    names = {s.name: s.compose_name for s in stackspec.build_stack(
        _experiments(rows, stackspec.Experiment), stackspec.COMPOSE_SITE).services} | {"sim-conductor": "sim-conductor"}
    assert set(names) == set(launched)
    assert set(compose) - set(stackspec.COMPOSE_INFRA) == set(names.values())
    for name, spec in launched.items():
        if name == "router":
            continue
        ours = compose[names[name]]
        prefix = next(p for p in stackspec.SERVICE_PREFIXES.values() if next(iter(spec.env)).startswith(p))
        assert set(ours["environment"]) == set(spec.env), name
        for key, value in spec.env.items():
            if not _site_key(key, prefix):
                assert ours["environment"][key] == value, (name, key)
        # Same program: the console script runs the module's main, like `python -m module`.
        module = spec.argv[spec.argv.index("-m") + 1]
        assert ours["command"] == [stackspec.SERVICE_TYPES[_service_of(module)].script], name
        assert (ours.get("restart", "no") != "no") == spec.restart, name


def _service_of(module: str) -> str:
    return next(n for n, t in stackspec.SERVICE_TYPES.items() if t.module == module)


def test_each_console_script_runs_the_same_entry_point_as_python_dash_m():
    """`cloud-audit` (compose) and `python -m cloud_audit` (launcher) must be the same program."""
    from importlib import metadata

    eps = {ep.name: ep for dist in metadata.distributions() for ep in dist.entry_points
           if ep.group == "console_scripts"}
    for kind in stackspec.SERVICE_TYPES.values():
        assert eps[kind.script].value.split(":")[0] == f"{kind.module}.__main__", kind.script


def test_site_settings_are_fields_of_the_models():
    fields = set()
    for kind in stackspec.SERVICE_TYPES.values():
        fields |= set(composecheck.load_model(kind.settings_model).model_fields)
    assert stackspec.SITE_SETTINGS <= fields


def test_prefixes_are_the_models_env_prefixes():
    for kind in stackspec.SERVICE_TYPES.values():
        model = composecheck.load_model(kind.settings_model)
        assert model.model_config["env_prefix"] == kind.env_prefix


def test_compose_override_for_a_built_in_scenario_adds_no_agent():
    override = stackspec.compose_override("S1", load_scenario("S1"))
    assert set(override["services"]) == {"sim-conductor"}
    assert "volumes" not in override["services"]["sim-conductor"]


def test_compose_override_command_rejects_an_unknown_scenario():
    proc = subprocess.run([sys.executable, "-m", "mindcavs.stackspec", "compose-override", "nope.toml"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "not found" in proc.stderr


def test_a_latency_profile_reaches_the_arbiter_only_when_it_is_not_the_default(tmp_path):
    from mec_arbiter.settings import ArbiterSettings

    experiments = _experiments(EXPERIMENTS["S2 mind"], launcher.Experiment)

    def arbiter_env(**kwargs):
        plan = launcher.plan_launch(experiments, tmp_path, router_port=17003, api_port=18003, **kwargs)
        return next(dict(s.env) for s in plan.services if s.name == "mec-arbiter")

    assert "ARBITER_LATENCY_PROFILE" not in arbiter_env()
    assert arbiter_env(latency_profile="rules-5g")["ARBITER_LATENCY_PROFILE"] == "rules-5g"
    # the launcher never imports a service, so it names the profiles itself: they must be the arbiter's
    assert set(stackspec.LATENCY_PROFILES) == set(ArbiterSettings.model_fields["latency_profile"].annotation.__args__)
    assert stackspec.DEFAULT_LATENCY_PROFILE == ArbiterSettings().latency_profile


def test_a_launch_of_a_two_region_scenario_starts_one_arbiter_per_region_each_with_its_own_identity(tmp_path):
    from mindcavs_proto import RegionsSpec

    regions = RegionsSpec(names=("west", "east"), boundaries_m=(120.0,), overlap_m=50.0)
    split = load_scenario("S2").model_copy(update={"regions": regions})
    experiments = [launcher.Experiment("S2", split, "mind", 1, 0)]
    plan = launcher.plan_launch(experiments, tmp_path, router_port=17004, api_port=18004)
    arbiters = {s.name: dict(s.env) for s in plan.services if s.name.startswith("mec-arbiter")}
    assert set(arbiters) == {"mec-arbiter-west", "mec-arbiter-east"}
    assert arbiters["mec-arbiter-west"]["ARBITER_MEC_ID"] == "mec-west"
    assert arbiters["mec-arbiter-east"]["ARBITER_MEC_REGION"] == "east"
    assert arbiters["mec-arbiter-west"]["ARBITER_KEY_FILE"].endswith("mec-west.key.pem")
    assert stackspec.identity_subjects(experiments)[-4:-2] == ["mec-west", "mec-east"]
    # experiments that disagree on regions cannot share their arbiters
    with pytest.raises(launcher.LaunchError, match="same MEC regions"):
        launcher.plan_launch([*experiments, launcher.Experiment("S2", load_scenario("S2"), "mind", 1, 0)],
                             tmp_path, router_port=17005, api_port=18005)


def test_region_routers_give_each_later_region_a_router_linked_to_the_roads_and_its_arbiter_connects_there(tmp_path):
    from mindcavs_proto import RegionsSpec

    regions = RegionsSpec(names=("a", "b", "c"), boundaries_m=(100.0, 200.0), overlap_m=50.0)
    split = load_scenario("S2").model_copy(update={"regions": regions})
    experiments = [launcher.Experiment("S2", split, "mind", 1, 0)]
    plan = launcher.plan_launch(experiments, tmp_path, router_port=17006, api_port=18006, region_routers=True)
    by_name = {s.name: s for s in plan.services}
    assert [s.name for s in plan.services][:3] == ["router", "router-b", "router-c"]
    for name in ("b", "c"):
        argv = by_name[f"router-{name}"].argv
        listen = argv[argv.index("--listen") + 1]
        assert argv[argv.index("--connect") + 1] == plan.endpoint and listen != plan.endpoint
        assert argv[argv.index("--config") + 1].endswith(f"zenoh-router-{name}.json5")
        assert Path(argv[argv.index("--config") + 1]).is_file()
        assert by_name[f"mec-arbiter-{name}"].env["ARBITER_ZENOH_CONNECT"] == listen
    assert by_name["mec-arbiter-a"].env["ARBITER_ZENOH_CONNECT"] == plan.endpoint
    with pytest.raises(launcher.LaunchError, match="needs a scenario with MEC regions"):
        launcher.plan_launch([launcher.Experiment("S2", load_scenario("S2"), "mind", 1, 0)], tmp_path / "x",
                             router_port=17007, api_port=18007, region_routers=True)
