"""Background traffic and jitter in the wire contract: new fields are omitted at their defaults, jitter is seeded."""

from __future__ import annotations

import json

import pytest
from mindcavs_proto import (
    BSM,
    ScenarioError,
    ScenarioSpec,
    TelemetryFrame,
    VehicleSpec,
    VehicleTelemetry,
    builtin_scenario_names,
    load_scenario,
)


def _mixed(**jitter: float) -> ScenarioSpec:
    data = {
        "name": "mixed", "timeout_s": 30.0, "road": {"lanes_count": 2},
        "vehicles": [
            {"vehicle_id": "V1", "lane": 1, "x_m": 50.0, "speed_mps": 11.0, "goal": "move to lane 2"},
            {"vehicle_id": "H1", "lane": 2, "x_m": 60.0, "speed_mps": 11.0, "goal": "keep lane", "connected": False},
        ],
    }
    if jitter:
        data["jitter"] = jitter
    return ScenarioSpec.model_validate(data)


def test_defaults_are_left_out_of_every_serialised_form() -> None:
    spec = VehicleSpec(vehicle_id="V1", lane=1, x_m=0.0, speed_mps=1.0, goal="keep lane")
    assert spec.connected and "connected" not in spec.model_dump_json() and "connected" not in spec.model_dump()
    bsm = BSM(vehicle_id="V1", step=0, sim_time_s=0.0, x_m=0.0, y_m=0.0, speed_mps=1.0, heading_rad=0.0, lane=1)
    assert "connected" not in bsm.model_dump_json()
    telemetry = VehicleTelemetry(vehicle_id="V1", x_m=0.0, y_m=0.0, speed_mps=1.0, lane=1, heading_rad=0.0)
    assert set(json.loads(telemetry.model_dump_json(exclude_none=True))) == {
        "vehicle_id", "x_m", "y_m", "speed_mps", "lane", "heading_rad"}


def test_non_default_values_are_written_and_read_back() -> None:
    telemetry = VehicleTelemetry(vehicle_id="H1", x_m=0.0, y_m=0.0, speed_mps=1.0, lane=1, heading_rad=0.0,
                                 connected=False, crashed=True)
    frame = TelemetryFrame(step=0, sim_time_s=0.0, vehicles=(telemetry,))
    text = frame.model_dump_json(exclude_none=True)
    assert '"connected":false' in text and '"crashed":true' in text
    assert TelemetryFrame.model_validate_json(text) == frame
    spec = _mixed()
    assert ScenarioSpec.model_validate_json(spec.model_dump_json()) == spec
    assert spec.connected_vehicle_ids == ("V1",)


@pytest.mark.parametrize("name", builtin_scenario_names())
def test_shipped_scenarios_serialise_as_before(name: str) -> None:
    # The config hash is over this dump: no new key may appear in it for the shipped, all-connected scenarios
    dump = load_scenario(name).model_dump(mode="json")
    assert "jitter" not in dump
    assert all(set(v) == {"vehicle_id", "lane", "x_m", "speed_mps", "goal", "priority_class"} for v in dump["vehicles"])


def test_config_hash_of_s1_is_unchanged() -> None:
    from sim_conductor.runfiles import config_hash

    # the hash S1 ia runs recorded before background traffic existed (manifest.json of a run at 0a5d318)
    assert config_hash(load_scenario("S1"), "ia").startswith("98b26cea74b7e560")


def test_a_background_vehicle_cannot_have_a_lane_goal(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        'name = "bad"\ntimeout_s = 10.0\n[road]\nlanes_count = 2\n'
        '[[vehicles]]\nvehicle_id = "H1"\nlane = 1\nx_m = 0.0\nspeed_mps = 10.0\ngoal = "move to lane 2"\n'
        'connected = false\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"bad.toml.*vehicle H1: a non-connected vehicle.*keep lane"):
        load_scenario(path)


def test_without_jitter_the_realised_scenario_is_the_scenario() -> None:
    spec = _mixed()
    assert spec.realised(3) is spec
    s4 = load_scenario("S4")
    assert s4.realised(9) is s4


def test_jitter_is_drawn_from_the_seed_within_its_bounds() -> None:
    spec = _mixed(position_m=2.0, speed_mps=0.5)
    first, again, other = spec.realised(1), spec.realised(1), spec.realised(2)
    assert first == again and first != other and first.jitter is None
    for seed in range(20):
        for base, moved in zip(spec.vehicles, spec.realised(seed).vehicles, strict=True):
            assert abs(moved.x_m - base.x_m) <= 2.0 and abs(moved.speed_mps - base.speed_mps) <= 0.5
            assert (moved.vehicle_id, moved.lane, moved.goal, moved.connected) == (
                base.vehicle_id, base.lane, base.goal, base.connected)
    assert len({spec.realised(seed).vehicles[0].x_m for seed in range(10)}) == 10
