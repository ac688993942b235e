"""Vehicle agent as a real process over a real router: request before control, execute-after-approval, fallback,
robustness to bad ticks, clean shutdown. The test plays the conductor and a fake arbiter."""

from __future__ import annotations

import pytest
from mindcavs_proto import Plan, PlanPrimitive

from .conftest import make_run, stop

CRUISE = 11.1111  # S1's 40 km/h


def _with_room(run):
    """The run with S1's V2 10 m further back (16 m behind V1). The fake arbiter approves V1's change into V2's lane
    at once; from the paper's start (a 1 m bumper gap) the agent's lateral gate rightly holds that cut-in back."""
    vehicles = [v.model_copy(update={"x_m": v.x_m - 10.0}) if v.vehicle_id == "V2" else v
                for v in run.scenario.vehicles]
    return run.model_copy(update={"scenario": run.scenario.model_copy(update={"vehicles": vehicles})})


def _ready(agent, bench_factory, run, arbiter_alive=True):
    bench = bench_factory(run, arbiter_alive)
    if arbiter_alive:
        agent.wait_for_log("arbiter alive")  # the fake arbiter's queryable is routed before its token
    return bench


def test_request_arrives_before_its_control_and_the_ack_applies_from_effective_step(agent, bench_factory):
    bench = _ready(agent, bench_factory, _with_room(make_run("mind")))
    # step_with_request: the intent is sent before the control that names it, and the arbiter receives the query
    request, query, control = bench.step_with_request(0)
    assert request.step == 0 and request.vehicle_id == "V1"
    assert (control.target_lane, control.status) == (1, "awaiting_approval")
    # direct proposal: the goal-directed plan, any conflict with V2 (behind in Lane 2) is the arbiter's job
    assert [p.target_lane for p in request.plan.primitives] == [2, 3, 4, 4]

    _, control = bench.step(1, requests_closed=(request.request_id,))
    assert control.status == "awaiting_approval" and control.request_id is None
    bench.answer(query, request, "ACK", decided_step=1, effective_step=4)
    for step in (2, 3):
        _, control = bench.step(step)
        assert (control.target_lane, control.status) == (1, "awaiting_approval"), step
    _, control = bench.step(4)
    assert (control.target_lane, control.status) == (2, "executing")
    assert control.target_speed_mps == pytest.approx(request.plan.primitives[0].speed_mps)
    # 2.5 s in Lane 2's primitive, then Lane 3; the world reports V1 in Lane 2 by then (a vehicle still two lanes
    # short of its plan would abandon it)
    for step in range(5, 29):
        _, control = bench.step(step, lanes={"V1": 2})
    assert control.target_lane == 2
    _, control = bench.step(29, lanes={"V1": 2})
    assert (control.target_lane, control.status) == (3, "executing")


def test_a_revised_plan_with_a_hold_is_executed_exactly(agent, bench_factory):
    bench = _ready(agent, bench_factory, _with_room(make_run("mind")))
    request, query, _ = bench.step_with_request(0)
    bench.step(1, requests_closed=(request.request_id,))
    revised = Plan(primitives=(
        PlanPrimitive(target_lane=1, speed_mps=13.5, hold_s=1.2),
        PlanPrimitive(target_lane=2, speed_mps=13.5, hold_s=2.5),
    ))
    bench.answer(query, request, "PLAN", decided_step=1, effective_step=8, plan=revised, latency_s=0.69)
    seen = {step: bench.step(step)[1] for step in range(2, 25)}
    assert all(seen[s].status == "awaiting_approval" and seen[s].target_lane == 1 for s in range(2, 8))
    assert all((seen[s].target_lane, seen[s].target_speed_mps, seen[s].status) == (1, 13.5, "executing")
               for s in range(8, 20))
    assert (seen[20].target_lane, seen[20].target_speed_mps) == (2, 13.5)


def test_no_reply_means_fallback_at_k_plus_2_and_a_retry(agent, bench_factory):
    bench = _ready(agent, bench_factory, make_run("mind"))
    request, _query, _ = bench.step_with_request(0)
    _, control = bench.step(1, requests_closed=(request.request_id,))
    assert control.status == "awaiting_approval"
    # the arbiter never answers: from k + 2 the agent waits (bounded, AGENT_REPLY_WAIT_WALL_S) and falls back
    _, control = bench.step(2)
    assert control.status == "fallback" and control.target_lane == 1
    assert control.target_speed_mps < CRUISE - 1.0  # slow down
    statuses, retries = [], []
    for step in range(3, 14):
        intents, control = bench.step(step)
        statuses.append(control.status)
        retries += [(step, r.request_id) for r in intents]
    assert set(statuses) == {"fallback"}  # stays conservative until a valid answer arrives
    assert [s for s, _ in retries] == [12]  # retried after the 1.0 s back-off
    bench.query_for(retries[0][1])
    assert "not received within 0.5 s wall: fallback" in agent.log()


def test_arbiter_gone_means_fallback_of_a_running_plan(agent, bench_factory):
    bench = _ready(agent, bench_factory, _with_room(make_run("mind")))
    request, query, _ = bench.step_with_request(0)
    bench.step(1, requests_closed=(request.request_id,))
    bench.answer(query, request, "ACK", decided_step=1, effective_step=3)
    for step in range(2, 6):
        _, control = bench.step(step)
    assert (control.target_lane, control.status) == (2, "executing")
    bench.arbiter_down()
    agent.wait_for_log("arbiter liveliness lost")
    _, control = bench.step(6)
    assert control.status == "fallback" and control.target_lane == 1  # keeps the lane it is reported in
    assert control.target_speed_mps < CRUISE - 1.0
    assert "arbiter gone: fallback" in agent.log()


def test_malformed_ticks_are_dropped_and_the_agent_keeps_serving(agent, bench_factory, zenoh_session):
    bench = _ready(agent, bench_factory, make_run("ia"))
    keys = bench.keys
    zenoh_session.put(keys.tick(), b"\xff not json")
    zenoh_session.put(keys.tick(), b'{"schema_version": 1, "run_id": "x", "step": -3}')
    _, control = bench.step(0)
    assert control.step == 0 and control.run_id == bench.run.run_id
    zenoh_session.put(keys.tick(), b"{}")
    _, control = bench.step(1)
    assert control.step == 1
    assert "dropping bad message" in agent.log()


def test_ia_and_unknown_controls_and_the_run_summary_at_the_final_tick(agent, bench_factory):
    bench = _ready(agent, bench_factory, make_run("ia"))
    controls = [bench.step(step)[1] for step in range(0, 5)]
    assert [c.step for c in controls] == list(range(5))
    assert all(c.request_id is None and c.status == "cruising" for c in controls)
    bench.tick(5, final=True)
    agent.wait_for_log("ended (final tick)")


def test_sigterm_exits_zero_even_with_a_query_in_flight(agent, bench_factory):
    bench = _ready(agent, bench_factory, make_run("mind"))
    bench.step(0)  # its query is never answered
    assert stop(agent.proc) == 0
    assert "ended (agent stopped)" in agent.log()


def _nack_then_retry_step(bench) -> int:
    request, query, _ = bench.step_with_request(0)
    bench.step(1, requests_closed=(request.request_id,))
    bench.answer(query, request, "NACK", decided_step=1, effective_step=4)
    for step in range(2, 40):
        intents, control = bench.step(step)
        assert control.target_lane == 1  # nothing approved: keeps its lane
        if intents:
            return step
    raise AssertionError("no retry after the NACK")


def test_fcfs_nack_is_retried_after_a_seeded_back_off_the_same_in_every_run(agent, bench_factory):
    bench = _ready(agent, bench_factory, make_run("fcfs", seed=5))
    first = _nack_then_retry_step(bench)
    assert 4 + 10 <= first <= 4 + 20  # 1.0 s back-off + up to 1.0 s jitter after the NACK takes effect
    bench.close()  # a second queryable holding the retry unanswered would delay every later reply
    agent.wait_for_log("arbiter liveliness lost")  # ... and that loss must not fall into the next run
    again = bench_factory(make_run("fcfs", seed=5).model_copy(update={"run_id": "it-again"}))
    agent.wait_for_log("arbiter alive", count=2)
    assert _nack_then_retry_step(again) == first


def test_marl_mode_answers_every_tick(agent, bench_factory):
    # Uses the MARL teammate's policy when it is installed, else keeps lane; either way one control per tick
    bench = _ready(agent, bench_factory, make_run("marl"), arbiter_alive=False)
    controls = [bench.step(step)[1] for step in range(0, 6)]
    assert [c.step for c in controls] == list(range(6))
    assert all(c.request_id is None and 1 <= c.target_lane <= 4 for c in controls)
