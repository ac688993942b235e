"""Proto: round trips through the codec, union decoding, goal phrases, scenario validation, schemas."""

from __future__ import annotations

import json

import pytest
from mindcavs_proto import (
    BSM,
    GENESIS_HASH,
    AckDecision,
    AuditRecord,
    Control,
    Decision,
    DecodeError,
    GoalPhraseError,
    Intent,
    IntentRequest,
    KeepLaneGoal,
    NackDecision,
    Observation,
    Plan,
    PlanDecision,
    PlanPrimitive,
    ReachLaneGoal,
    ScenarioError,
    SceneGrid,
    TakeExitGoal,
    Tick,
    ValidatorVerdict,
    compute_hash,
    decode,
    encode,
    load_scenario,
    make_decision,
    parse_goal_phrase,
    seal,
)
from mindcavs_proto.schema import WIRE_TYPES, export, json_schemas


def _observation() -> Observation:
    return Observation(
        vehicle_id="V1", step=3, sim_time_s=0.3, x_m=60.0, y_m=0.0, heading_rad=0.0, speed_mps=11.1, lane=1,
        scene=SceneGrid(cell_length_m=5.0, behind_m=10.0, ahead_m=10.0, rows=("..E.", "x...")),
    )


def _request() -> IntentRequest:
    plan = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=12.0, hold_s=4.0),))
    intent = Intent(goal="move to the rightmost lane", maneuver="multi_lane_change", horizon_s=4.0)
    return IntentRequest(
        request_id="r:V1:3", run_id="r", vehicle_id="V1", step=3, sim_time_s=0.3,
        intent=intent, plan=plan, observation=_observation(),
    )


def test_request_round_trip_is_equal_and_goal_phrase_became_structured():
    request = _request()
    back = decode(IntentRequest, encode(request))
    assert back == request
    assert back.intent.goal == ReachLaneGoal(lane="rightmost")


def test_decision_union_decodes_by_kind():
    common = dict(
        request_id="r:V1:3", run_id="r", vehicle_id="V1", mec_id="mec-1", decided_step=4, effective_step=7,
        modelled_latency_s=0.335, rationale="clear", reasoner="rules", verdict=ValidatorVerdict(ok=True),
    )
    ack = AckDecision(approved_plan=_request().plan, **common)
    nack = NackDecision(**{**common, "verdict": ValidatorVerdict(ok=False, reasons=("conflict",))})
    assert isinstance(decode(Decision, encode(ack)), AckDecision)
    decoded_nack = decode(Decision, encode(nack))
    assert isinstance(decoded_nack, NackDecision) and decoded_nack.approved_plan is None


def test_make_decision_picks_the_class_of_its_kind_and_refuses_a_nack_with_a_plan():
    common = dict(
        request_id="r:V1:3", run_id="r", vehicle_id="V1", mec_id="mec-1", decided_step=4, effective_step=7,
        modelled_latency_s=0.335, rationale="clear", reasoner="rules", verdict=ValidatorVerdict(ok=True),
    )
    plan = _request().plan
    assert make_decision(kind="ACK", approved_plan=plan, **common) == AckDecision(approved_plan=plan, **common)
    assert isinstance(make_decision(kind="PLAN", approved_plan=plan, **common), PlanDecision)
    assert make_decision(kind="NACK", **common) == NackDecision(**common)
    with pytest.raises(ValueError, match="NACK"):
        make_decision(kind="NACK", approved_plan=plan, **common)


def test_decode_rejects_unknown_fields_and_names_the_field():
    data = json.loads(encode(Control(run_id="r", vehicle_id="V1", step=0, target_lane=1, target_speed_mps=10)))
    data["warp_drive"] = True
    with pytest.raises(DecodeError, match="warp_drive"):
        decode(Control, json.dumps(data).encode())
    with pytest.raises(DecodeError):
        decode(Control, b"not json")


def test_a_control_lateral_offset_is_bounded_finite_and_omitted_at_the_centre():
    base = dict(run_id="r", vehicle_id="V1", step=0, target_lane=1, target_speed_mps=10)
    assert "lateral_offset_m" not in encode(Control(**base)).decode()  # controls of old keep their bytes
    shifted = Control(**base, lateral_offset_m=-0.7)
    assert decode(Control, encode(shifted)).lateral_offset_m == -0.7
    for bad in ("1.5", "-2", "NaN", "Infinity"):
        data = json.loads(encode(Control(**base)))
        raw = json.dumps(data)[:-1] + f', "lateral_offset_m": {bad}}}'
        with pytest.raises(DecodeError, match="lateral_offset_m"):
            decode(Control, raw.encode())


def test_lane_zero_is_refused_because_lanes_start_at_one():
    with pytest.raises(ValueError):
        BSM(vehicle_id="V1", step=0, sim_time_s=0, x_m=0, y_m=0, speed_mps=1, heading_rad=0, lane=0)


def test_models_are_frozen():
    control = Control(run_id="r", vehicle_id="V1", step=0, target_lane=1, target_speed_mps=10)
    with pytest.raises(ValueError):
        control.step = 5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("phrase", "goal"),
    [
        ("move to the rightmost lane", ReachLaneGoal(lane="rightmost")),
        ("  Move to the LEFTMOST lane. ", ReachLaneGoal(lane="leftmost")),
        ("change to lane 3", ReachLaneGoal(lane=3)),
        ("keep lane", KeepLaneGoal()),
        ("take the exit on the right within 60 s", TakeExitGoal(within_s=60.0)),
        ("take the exit on the right within 45 seconds", TakeExitGoal(within_s=45.0)),
    ],
)
def test_goal_phrases(phrase, goal):
    assert parse_goal_phrase(phrase) == goal


def test_unknown_phrase_names_the_phrase_and_the_understood_forms():
    with pytest.raises(GoalPhraseError) as err:
        parse_goal_phrase("overtake everyone")
    assert "overtake everyone" in str(err.value) and "move to the rightmost lane" in str(err.value)


def test_builtin_scenarios_match_the_paper():
    s1, s2, s3 = (load_scenario(n) for n in ("S1", "S2", "S3"))
    assert s1.target_vehicle_ids == ("V1",) and s1.vehicle("V1").goal.target_lane(s1.road.lanes_count) == 4
    assert s2.target_vehicle_ids == ("V1", "V2") and s2.vehicle("V2").goal.target_lane(4) == 1
    assert s3.road.exit is not None and s3.road.exit_lane == 5 and s3.vehicle("V1").goal.kind == "take_exit"
    for s in (s1, s2, s3):
        assert abs(s.vehicle("V1").speed_mps * 3.6 - 40) < 0.01


def test_bad_scenario_file_names_the_setting(tmp_path):
    text = (load_scenario.__globals__["SCENARIO_DIR"] / "S1.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('goal = "keep lane"', 'goal = "do a barrel roll"'))
    with pytest.raises(ScenarioError, match="vehicles.1.goal.*barrel roll"):
        load_scenario(bad)
    bad.write_text(text.replace("lane = 2", "lane = 9"))
    with pytest.raises(ScenarioError, match="lane 9 is outside"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario("S99")


def test_exit_goal_needs_an_exit(tmp_path):
    text = (load_scenario.__globals__["SCENARIO_DIR"] / "S1.toml").read_text()
    bad = tmp_path / "noexit.toml"
    bad.write_text(text.replace('"move to the rightmost lane"', '"take the exit on the right"'))
    with pytest.raises(ScenarioError, match="needs a road with an exit"):
        load_scenario(bad)


def test_audit_hash_changes_when_any_field_changes():
    request = _request()
    record = seal(
        AuditRecord(
            record_id="mec-1:0", mec_id="mec-1", seq=0, run_id="r", request_id=request.request_id, vehicle_id="V1",
            kind="ACK", step=4, sim_time_s=0.4, effective_step=7, wall_time_unix_s=1.0, arbitration_latency_ms=0.1,
            reasoner="rules", config_version="v1", intent=request.intent, plan=request.plan,
            approved_plan=request.plan, observation=request.observation, rationale="clear",
            verdict=ValidatorVerdict(ok=True), prev_hash=GENESIS_HASH,
        )
    )
    assert record.hash == compute_hash(record) and len(record.hash) == 64
    tampered = record.model_copy(update={"rationale": "changed"})
    assert compute_hash(tampered) != record.hash
    assert decode(AuditRecord, encode(record)).hash == record.hash


def test_tick_carries_bsms():
    bsm = BSM(vehicle_id="V1", step=1, sim_time_s=0.1, x_m=1, y_m=0, speed_mps=1, heading_rad=0, lane=1)
    tick = Tick(run_id="r", step=1, sim_time_s=0.1, bsms=(bsm,), requests_closed=("r:V1:0",))
    assert decode(Tick, encode(tick)).bsms[0] == bsm


def test_json_schema_export_covers_every_type(tmp_path):
    schemas = json_schemas()
    assert set(schemas) == set(WIRE_TYPES)
    assert "oneOf" in json.dumps(schemas["Decision"]) or "anyOf" in json.dumps(schemas["Decision"])
    paths = export(tmp_path)
    assert len(paths) == len(WIRE_TYPES) and all(json.loads(p.read_text()) for p in paths)


def test_a_turn_signal_is_minus_one_zero_or_plus_one_and_omitted_while_off():
    fields = dict(vehicle_id="V1", step=1, sim_time_s=0.1, x_m=1, y_m=0, speed_mps=1, heading_rad=0, lane=2)
    assert "turn_signal" not in BSM(**fields).model_dump_json()
    assert decode(BSM, BSM(**fields, turn_signal=-1).model_dump_json()).turn_signal == -1
    for bad in (2, -2, True, 0.5):
        with pytest.raises(ValueError):
            BSM(**fields, turn_signal=bad)
