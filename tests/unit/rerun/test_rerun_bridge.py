"""The bridge core fed in-process: one recording per run, every decision once, plans drawn and cleared, shutdown."""

from __future__ import annotations

from mindcavs_proto import AuditRecord, RunResult, ValidatorVerdict, load_scenario, seal
from rerun_bridge.node import EARLY_KEEP_S, RECORDING_FILE
from rerun_bridge.readback import component_steps, summarize
from rerun_bridge.synthetic import synthetic_run


def _result(run_id: str, steps: int) -> RunResult:
    return RunResult(run_id=run_id, scenario="S1", mode="mind", seed=0, completed=True, completion_time_s=6.0,
                     gap_violations=0, unnecessary_braking=0, unnecessary_braking_windowed=0,
                     decisions={"ACK": 1, "PLAN": 1, "NACK": 0}, steps=steps)


def test_a_run_becomes_one_recording_with_vehicles_decisions_and_the_tick_time_range(make_bridge, s1_run, tmp_path):
    bridge = make_bridge()
    for message in s1_run.in_order():
        bridge.handle(message)
    path = tmp_path / "out" / s1_run.run_id / RECORDING_FILE
    assert bridge.closed == [path]  # closed on the final tick (no linger)
    summary = summarize(path)
    assert summary.vehicles == {"V1", "V2"}
    assert [(step, level) for step, level, _ in summary.decisions] == [(r.step, r.kind) for r in s1_run.audits]
    assert "V1" in summary.decisions[0][2] and s1_run.audits[0].rationale in summary.decisions[0][2]
    last = s1_run.ticks[-1]
    assert summary.time_range["step"] == (0, last.step)
    assert summary.time_range["sim_time"][0] == 0.0
    assert abs(summary.time_range["sim_time"][1] - last.sim_time_s) < 1e-6
    assert summary.count("/metrics/speed_kmh/V1", "Scalars:scalars") == len(s1_run.ticks)
    assert summary.count("/metrics/min_distance_m", "Scalars:scalars") == len(s1_run.ticks)
    assert summary.count("/metrics/arbitration_latency_ms", "Scalars:scalars") == len(s1_run.audits)
    road = {"/world/road/edges", "/world/road/separators", "/world/road/lane_numbers", "/run"}
    assert road <= summary.static_entities
    assert summary.blueprints == 1


def test_status_changes_become_state_changes(make_bridge, s1_run, tmp_path):
    bridge = make_bridge()
    for message in s1_run.in_order():
        bridge.handle(message)
    path = bridge.closed[0]
    v1 = [c.status for c in s1_run.controls if c.vehicle_id == "V1"]
    transitions = [i for i in range(len(v1)) if i == 0 or v1[i] != v1[i - 1]]
    assert component_steps(path, "/status/V1", "StateChange:state") == transitions


def test_each_run_gets_its_own_recording(make_bridge, tmp_path):
    bridge = make_bridge()
    first = synthetic_run(40)
    second = synthetic_run(30, scenario=load_scenario("S2"), seed=3)
    for message in [*first.in_order(), *second.in_order()]:
        bridge.handle(message)
    assert [p.parent.name for p in bridge.closed] == [first.run_id, second.run_id]
    assert summarize(bridge.closed[0]).time_range["step"] == (0, 40)
    assert summarize(bridge.closed[1]).time_range["step"] == (0, 30)
    assert len(summarize(bridge.closed[1]).decisions) == len(second.audits)


def test_decisions_after_the_final_tick_are_kept_until_the_run_result(make_bridge, s1_run, clock):
    bridge = make_bridge(linger_s=30.0)
    late = s1_run.audits[-1]
    for message in s1_run.in_order():
        if message is not late:
            bridge.handle(message)
    assert bridge.open_runs == [s1_run.run_id]  # final tick seen, still open for late records
    clock.now += 10.0
    bridge.expire()
    bridge.handle(late)
    bridge.handle(_result(s1_run.run_id, len(s1_run.ticks)))
    assert bridge.open_runs == []
    assert len(summarize(bridge.closed[0]).decisions) == len(s1_run.audits)


def test_a_finished_run_without_result_closes_after_the_linger_time(make_bridge, s1_run, clock):
    bridge = make_bridge(linger_s=5.0)
    for message in s1_run.in_order():
        bridge.handle(message)
    clock.now += 4.9
    bridge.expire()
    assert bridge.open_runs == [s1_run.run_id]
    clock.now += 0.2
    bridge.expire()
    assert bridge.open_runs == [] and len(bridge.closed) == 1


def test_messages_of_runs_whose_start_was_not_seen_are_not_recorded(make_bridge, s1_run, tmp_path):
    bridge = make_bridge()
    for message in s1_run.in_order()[1:]:  # joined after tick 0
        bridge.handle(message)
    assert bridge.closed == [] and bridge.open_runs == []
    assert not (tmp_path / "out").exists()


def test_stopping_mid_run_keeps_everything_received(make_bridge, s1_run):
    bridge = make_bridge()
    for message in s1_run.in_order():
        if getattr(message, "step", 0) > 25:
            break
        bridge.handle(message)
    bridge.close_all()
    summary = summarize(bridge.closed[0])
    assert summary.time_range["step"] == (0, 25)
    assert len(summary.decisions) == sum(1 for r in s1_run.audits if r.step <= 25)


def test_plans_are_drawn_from_submission_and_cleared_at_their_horizon(make_bridge):
    bridge = make_bridge()
    s1_run = synthetic_run(150)
    for message in s1_run.in_order():
        bridge.handle(message)
    path = bridge.closed[0]
    plan_record = s1_run.audits[0]
    proposed = "/world/plans/V1/proposed"
    approved = "/world/plans/V1/approved"
    assert component_steps(path, proposed, "LineStrips2D:strips") == [plan_record.observation.step]
    assert component_steps(path, approved, "LineStrips2D:strips") == [plan_record.step]
    # Proposed: 7.5 s of plan from the submission step; approved: waits until the effective step, then 8.5 s.
    assert component_steps(path, proposed, "Clear:is_recursive") == [plan_record.observation.step + 75]
    assert component_steps(path, approved, "Clear:is_recursive") == [plan_record.effective_step + 85]


def test_plans_still_shown_at_the_end_of_the_run_end_with_it(make_bridge, s1_run):
    bridge = make_bridge()
    for message in s1_run.in_order():
        bridge.handle(message)
    final = s1_run.ticks[-1].step
    assert component_steps(bridge.closed[0], "/world/plans/V1/approved", "Clear:is_recursive") == [final]


def test_a_nack_clears_the_proposed_plan_and_draws_no_approved_one(make_bridge, s1_run):
    bridge = make_bridge()
    first = s1_run.audits[0]
    nack = seal(AuditRecord.model_validate({
        **first.model_dump(), "kind": "NACK", "approved_plan": None, "rationale": "conflict with V2",
        "verdict": ValidatorVerdict(ok=False, reasons=("gap below d_safe",), conflicts_with=("V2",)), "hash": "",
    }))
    for message in s1_run.in_order():
        bridge.handle(nack if message is first else message)
    path = bridge.closed[0]
    assert component_steps(path, "/world/plans/V1/proposed", "Clear:is_recursive") == [nack.step]
    assert component_steps(path, "/world/plans/V1/approved", "LineStrips2D:strips") == []
    summary = summarize(path)
    assert summary.decisions[0][1] == "NACK"
    assert "gap below d_safe" in summary.decisions[0][2] and "V2" in summary.decisions[0][2]


def test_a_run_result_that_overtakes_the_last_ticks_and_records_does_not_close_the_run(make_bridge, s1_run):
    # separate subscriptions deliver in any order: seen under load, the RunResult came before the final ticks
    bridge = make_bridge(linger_s=30.0)
    messages = s1_run.in_order()
    cut = len(messages) - 15
    result = _result(s1_run.run_id, len(s1_run.ticks))
    result = result.model_copy(update={"decisions": {"ACK": len(s1_run.audits), "PLAN": 0, "NACK": 0}})
    late_audits = [m for m in messages[:cut] if m in s1_run.audits][-1:]
    for message in messages[:cut]:
        if message not in late_audits:
            bridge.handle(message)
    bridge.handle(result)
    assert bridge.open_runs == [s1_run.run_id]  # the final tick is still to come
    for message in messages[cut:]:
        bridge.handle(message)
    assert bridge.open_runs == [s1_run.run_id]  # final tick in, one decision the result counts still missing
    for message in late_audits:
        bridge.handle(message)
    assert bridge.open_runs == []
    summary = summarize(bridge.closed[0])
    assert summary.time_range["step"] == (0, s1_run.ticks[-1].step)
    assert len(summary.decisions) == len(s1_run.audits)


def test_messages_that_overtake_the_first_tick_are_recorded_once_it_arrives(make_bridge, s1_run):
    # an audit record (another subscription) delivered before tick 0, which starts the run
    bridge = make_bridge()
    messages = s1_run.in_order()
    first_tick = messages[0]
    early = [m for m in messages if m in s1_run.audits][:1]
    for message in early + [m for m in messages if m not in early]:
        bridge.handle(message)
    assert first_tick is s1_run.ticks[0] and early
    summary = summarize(bridge.closed[0])
    assert len(summary.decisions) == len(s1_run.audits)


def test_messages_of_a_run_that_never_starts_are_dropped_after_a_while(make_bridge, s1_run, clock):
    bridge = make_bridge()
    for message in s1_run.in_order()[1:]:  # tick 0 never comes
        bridge.handle(message)
    assert bridge._early  # kept for the first tick a while ...
    clock.now += EARLY_KEEP_S + 0.1
    bridge.expire()
    assert not bridge._early and bridge.closed == []  # ... then dropped, nothing recorded


def test_a_road_split_into_mec_regions_shows_its_boundaries_and_which_mec_decided(make_bridge, tmp_path):
    from mindcavs_proto import RegionsSpec

    regions = RegionsSpec(names=("west", "east"), boundaries_m=(120.0,), overlap_m=40.0)
    run = synthetic_run(60, scenario=load_scenario("S1").model_copy(update={"regions": regions}))
    bridge = make_bridge()
    for message in run.in_order():
        bridge.handle(message)
    summary = summarize(tmp_path / "out" / run.run_id / RECORDING_FILE)
    assert {"/world/road/regions/boundaries", "/world/road/regions/overlap",
            "/world/road/regions/labels"} <= summary.static_entities
    assert all(f"by {r.mec_id}" in text for (_, _, text), r in zip(summary.decisions, run.audits, strict=True))
    # one region: nothing of it in the recording
    plain = synthetic_run(60, run_id="S1-mind-s9")
    for message in plain.in_order():
        bridge.handle(message)
    assert not {e for e in summarize(tmp_path / "out" / plain.run_id / RECORDING_FILE).static_entities
                if "regions" in e}
