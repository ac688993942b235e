"""`mindcavs scenario generate`: seeded, physically sensible traffic written as an ordinary scenario file."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from mindcavs_proto import VEHICLE_LENGTH_M, load_scenario
from typer.testing import CliRunner

from mindcavs import launcher, stackspec
from mindcavs.cli import app
from mindcavs.traffic import SAFE_TIME_GAP_S, TrafficParams, generate, to_toml

DATA = Path(__file__).resolve().parents[2] / "data" / "traffic"
CASES = [TrafficParams(vehicles=n, connected_share=p, goal_share=g, lanes=lanes, seed=seed)
         for n, p, g, lanes, seed in itertools.product((1, 5, 8, 13, 32), (1.0, 0.5, 0.0), (0.5, 1.0), (2, 4),
                                                       range(3))]


@pytest.mark.parametrize("params", CASES, ids=lambda p: p.name + f"_l{p.lanes}")
def test_generated_starts_keep_headways_and_staggers_even_after_jitter(params: TrafficParams) -> None:
    spec = generate(params)
    assert len(spec.vehicles) == params.vehicles
    jitter_m = spec.jitter.position_m
    for a, b in itertools.combinations(spec.vehicles, 2):
        dx_m = abs(a.x_m - b.x_m) - 2 * jitter_m  # the worst case of both offsets
        if a.lane == b.lane:
            fastest_mps = max(a.speed_mps, b.speed_mps) + spec.jitter.speed_mps
            assert dx_m >= VEHICLE_LENGTH_M + spec.d_safe_m + SAFE_TIME_GAP_S * fastest_mps, (a, b)
        elif abs(a.lane - b.lane) == 1:
            assert dx_m > spec.d_safe_m, (a, b)  # nobody level with a neighbour within d_safe
    connected = [v for v in spec.vehicles if v.connected]
    assert len(connected) == round(params.connected_share * params.vehicles)
    assert len(spec.target_vehicle_ids) == round(params.goal_share * len(connected))
    assert all(v.vehicle_id.startswith("V") for v in connected)
    assert all(v.vehicle_id.startswith("H") and v.goal.kind == "keep_lane" for v in spec.vehicles if not v.connected)
    for v in spec.vehicles:
        if v.goal.kind == "reach_lane":
            assert v.goal.lane != v.lane
    last_x_m = max(v.x_m for v in spec.vehicles) + jitter_m
    assert spec.road.length_m >= last_x_m + spec.timeout_s * spec.road.speed_limit_mps


def test_the_same_parameters_give_the_same_file_and_the_seed_changes_it() -> None:
    params = TrafficParams(vehicles=12, connected_share=0.5, seed=4)
    assert to_toml(generate(params)) == to_toml(generate(params))
    assert to_toml(generate(params)) != to_toml(generate(TrafficParams(vehicles=12, connected_share=0.5, seed=5)))


def test_cli_writes_a_file_that_loads_back_as_the_generated_scenario(tmp_path: Path) -> None:
    out = tmp_path / "my.toml"
    result = CliRunner().invoke(app, ["scenario", "generate", "--vehicles", "10", "--connected-share", "0.5",
                                      "--goal-share", "0.4", "--lanes", "4", "--seed", "7", "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text(encoding="utf-8")
    assert "[[vehicles]]" in text and "connected = false" in text and "[jitter]" in text
    expected = generate(TrafficParams(vehicles=10, connected_share=0.5, goal_share=0.4, lanes=4, seed=7))
    assert load_scenario(out) == expected


def test_cli_names_a_bad_setting() -> None:
    result = CliRunner().invoke(app, ["scenario", "generate", "--vehicles", "4", "--connected-share", "1.5",
                                      "--out", "x.toml"])
    assert result.exit_code == 2 and "connected-share" in result.output


# Files named as the generator names them; hand-made fixtures (collapse12, traffic12, traffic24) sit beside them.
@pytest.mark.parametrize("path", sorted(DATA.glob("traffic_n*_c*_g*_s*.toml")), ids=lambda p: p.stem)
def test_committed_traffic_files_are_what_the_generator_writes(path: Path) -> None:
    spec = load_scenario(path)
    assert spec.name == path.stem
    n, c, g, s = (int(part[1:]) for part in spec.name.split("_")[1:])
    regenerated = generate(TrafficParams(vehicles=n, connected_share=c / 100, goal_share=g / 100, seed=s,
                                         stop_at_goals=spec.stop_at_goals))
    assert spec == regenerated


def test_background_vehicles_get_no_agent_process(tmp_path: Path) -> None:
    spec = load_scenario(DATA / "traffic_n6_c50_g50_s0.toml")
    experiment = stackspec.Experiment("mixed.toml", spec, "mind", 1, 0)
    stack = stackspec.build_stack([experiment], stackspec.local_site(tmp_path))
    agents = {s.env["AGENT_VEHICLE_ID"] for s in stack.services if s.type and s.type.service == "vehicle-agent"}
    assert agents == set(spec.connected_vehicle_ids) and len(agents) == 3
    assert ("vehicle-agent", "H1") not in stack.waits_for


def test_an_id_connected_in_one_experiment_and_background_in_another_cannot_share_a_launch(tmp_path: Path) -> None:
    mixed = load_scenario(DATA / "traffic_n6_c50_g50_s0.toml")
    data = mixed.model_dump()
    data["name"] = "renamed"
    for v in data["vehicles"]:
        if v["vehicle_id"] == "H1":
            v["vehicle_id"] = "V1"
        elif v["vehicle_id"] == "V1":
            v["vehicle_id"] = "X1"
    other = type(mixed).model_validate(data)
    experiments = [launcher.Experiment("a.toml", mixed, "mind", 1, 0),
                   launcher.Experiment("b.toml", other, "mind", 1, 0)]
    with pytest.raises(launcher.LaunchError, match="V1 is connected in a.toml but background traffic in b.toml"):
        launcher.plan_launch(experiments, tmp_path)


def test_regions_split_the_stretch_the_traffic_drives_and_survive_the_toml(tmp_path: Path) -> None:
    params = TrafficParams(vehicles=12, seed=3, regions=3, region_overlap_m=80.0)
    spec = generate(params)
    assert spec.name.endswith("_r3") and generate(TrafficParams(vehicles=12, seed=3)).regions is None
    regions = spec.regions
    assert regions.names == ("r1", "r2", "r3") and regions.overlap_m == 80.0
    first_m = min(v.x_m for v in spec.vehicles)
    assert first_m < regions.boundaries_m[0] < regions.boundaries_m[1] < spec.road.length_m
    path = tmp_path / "split.toml"
    path.write_text(to_toml(spec), encoding="utf-8")
    assert load_scenario(path) == spec
    with pytest.raises(ValueError, match="--regions"):
        generate(TrafficParams(vehicles=12, regions=0))


def test_generated_traffic_runs_its_whole_horizon_unless_asked_to_stop_at_goals(tmp_path: Path) -> None:
    horizon = generate(TrafficParams(vehicles=6, seed=2))
    assert horizon.stop_at_goals is False and "stop_at_goals = false" in to_toml(horizon)
    out = tmp_path / "stop.toml"
    result = CliRunner().invoke(app, ["scenario", "generate", "--vehicles", "6", "--seed", "2", "--stop-at-goals",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    stopping = load_scenario(out)
    assert stopping.stop_at_goals is True and "stop_at_goals" not in out.read_text(encoding="utf-8")
    assert stopping.model_copy(update={"stop_at_goals": False}) == horizon


def test_the_paper_scenarios_stop_at_their_goals_and_keep_their_bytes() -> None:
    for name in ("S1", "S2", "S3", "S4"):
        spec = load_scenario(name)
        assert spec.stop_at_goals is True and "stop_at_goals" not in spec.model_dump_json()
