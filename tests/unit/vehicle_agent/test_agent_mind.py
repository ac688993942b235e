"""MIND-CAVs execute-after-approval state machine: requests, reply rule, decisions, fallback and retries."""

from __future__ import annotations

import pytest
from mindcavs_proto import KeepLaneGoal, Plan, PlanPrimitive, ReachLaneGoal
from vehicle_agent.domain.mind import FALLBACK_SLOWDOWN_MPS, SEEK_HOLD_S, MindAgent
from vehicle_agent.domain.planner import SPEED_ADJUST_MPS

RIGHTMOST = ReachLaneGoal(lane="rightmost")
CRUISE = 40 / 3.6


def _agent(mk, goal=RIGHTMOST, **kwargs) -> MindAgent:
    agent = MindAgent("V1", goal, mk.road4, 0.1, **kwargs)
    agent.reset("run")
    return agent


def _alone(mk, step: int, lane: int = 1, x_m: float | None = None):
    """V1 alone on the road (free-road plans change lane at once)."""
    x = 56.0 + CRUISE * step * 0.1 if x_m is None else x_m
    return mk.obs("V1", [mk.bsm("V1", x, lane, step=step)], step=step)


def _tick(agent: MindAgent, obs):
    return agent.on_tick(obs, obs.step, obs.sim_time_s)


def test_keep_lane_never_requests_and_cruises(mk):
    agent = _agent(mk, goal=KeepLaneGoal())
    for step in range(30):
        out = _tick(agent, _alone(mk, step))
        assert out.request is None
        assert (out.target_lane, out.status) == (1, "cruising")
        assert out.target_speed_mps == pytest.approx(CRUISE)


def test_request_is_created_once_with_a_step_stamped_id(mk):
    agent = _agent(mk)
    first = _tick(agent, _alone(mk, 0))
    assert first.request is not None
    assert first.request.request_id == "run:V1:0"
    assert (first.request.run_id, first.request.vehicle_id, first.request.step) == ("run", "V1", 0)
    assert first.request.observation.vehicle_id == "V1"
    assert first.status == "awaiting_approval"
    # keeps lane and speed while waiting
    assert (first.target_lane, first.target_speed_mps) == (1, pytest.approx(CRUISE))
    second = _tick(agent, _alone(mk, 1))
    assert second.request is None
    assert second.status == "awaiting_approval"
    assert agent.counters.requests == 1


def test_reply_is_needed_from_k_plus_2(mk):
    agent = _agent(mk)
    assert agent.pending_request_needing_reply(0) is None
    _tick(agent, _alone(mk, 0))
    assert agent.pending_request_needing_reply(0) is None
    assert agent.pending_request_needing_reply(1) is None
    _tick(agent, _alone(mk, 1))
    assert agent.pending_request_needing_reply(2) == "run:V1:0"
    assert agent.pending_request_needing_reply(5) == "run:V1:0"


def test_a_received_decision_no_longer_needs_waiting_for(mk):
    agent = _agent(mk)
    out = _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=4, plan=out.request.plan))
    assert agent.pending_request_needing_reply(2) is None


def test_ack_applies_only_from_the_effective_step(mk):
    agent = _agent(mk)
    plan = _tick(agent, _alone(mk, 0)).request.plan
    assert plan.primitives[0].target_lane == 2  # free road: the first primitive changes lane at once
    # the decision arrives early (step 1), before it takes effect at step 5
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=5, latency_s=0.335, plan=plan))
    for step in range(1, 5):
        out = _tick(agent, _alone(mk, step))
        assert (out.target_lane, out.status) == (1, "awaiting_approval"), step
    out = _tick(agent, _alone(mk, 5))
    assert (out.target_lane, out.status) == (2, "executing")
    assert agent.executor is not None and agent.executor.start_step == 5
    assert agent.counters.acks == 1


def test_delivery_time_of_a_decision_does_not_change_behaviour(mk):
    def run(deliver_at: int):
        agent = _agent(mk)
        plan = _tick(agent, _alone(mk, 0)).request.plan
        decision = mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=4, plan=plan)
        outs = []
        for step in range(1, 12):
            if step == deliver_at:
                agent.on_decision(decision)
            out = _tick(agent, _alone(mk, step))
            outs.append((out.target_lane, out.target_speed_mps, out.status))
        return outs

    assert run(1) == run(2)


def test_revised_plan_is_executed_instead_of_the_proposed_one(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    revised = Plan(
        primitives=(
            PlanPrimitive(target_lane=1, speed_mps=9.0, hold_s=2.0),
            PlanPrimitive(target_lane=2, speed_mps=9.0, hold_s=4.0),
        )
    )
    agent.on_decision(mk.decision("PLAN", "run:V1:0", decided_step=1, effective_step=8, latency_s=0.69, plan=revised))
    outs = {step: _tick(agent, _alone(mk, step)) for step in range(1, 30)}
    assert outs[8].target_lane == 1 and outs[8].status == "executing"
    assert outs[8].target_speed_mps == pytest.approx(9.0)
    assert outs[27].target_lane == 1 and outs[28].target_lane == 2  # 2.0 s after the effective step
    assert agent.counters.revised_plans == 1


def test_nack_drops_the_request_and_retries_after_the_back_off(mk):
    agent = _agent(mk, retry_backoff_s=1.0)
    _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("NACK", "run:V1:0", decided_step=1, effective_step=4))
    outs = {step: _tick(agent, _alone(mk, step)) for step in range(1, 16)}
    assert outs[3].status == "awaiting_approval"
    assert outs[4].status == "cruising"
    assert all(outs[s].request is None for s in range(1, 14))
    assert all(outs[s].target_lane == 1 for s in range(1, 16))
    assert outs[14].request is not None and outs[14].request.request_id == "run:V1:14"
    assert agent.counters.nacks == 1


def test_reply_timeout_means_fallback_slower_speed_and_a_later_retry(mk):
    agent = _agent(mk, retry_backoff_s=1.0)
    _tick(agent, _alone(mk, 0))
    _tick(agent, _alone(mk, 1))
    agent.on_reply_timeout("run:V1:0")
    assert agent.pending_request_needing_reply(2) is None
    out = _tick(agent, _alone(mk, 2))
    assert out.status == "fallback"
    assert out.target_lane == 1
    assert out.target_speed_mps == pytest.approx(CRUISE - FALLBACK_SLOWDOWN_MPS)
    later = {step: _tick(agent, _alone(mk, step)) for step in range(3, 14)}
    assert all(later[s].request is None for s in range(3, 12))
    assert later[12].request is not None
    assert later[13].status == "fallback"  # stays conservative until a valid answer arrives
    assert agent.counters.reply_timeouts == 1 and agent.counters.fallbacks == 1


def test_an_undelivered_reply_at_k_plus_2_is_a_timeout(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    _tick(agent, _alone(mk, 1))
    out = _tick(agent, _alone(mk, 2))  # nothing delivered, no timeout reported: the agent does not wait for ever
    assert out.status == "fallback"


def test_an_early_error_reply_takes_effect_only_at_k_plus_2(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    agent.on_reply_timeout("run:V1:0")
    assert _tick(agent, _alone(mk, 1)).status == "awaiting_approval"
    assert _tick(agent, _alone(mk, 2)).status == "fallback"


def test_late_decision_is_treated_as_a_timeout(mk):
    agent = _agent(mk, delta_max_s=1.0)
    plan = _tick(agent, _alone(mk, 0)).request.plan
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=16, latency_s=1.5, plan=plan))
    outs = {step: _tick(agent, _alone(mk, step)) for step in range(1, 25)}
    # waits until delta_max has passed in sim time (an answer with latency 1.0 s would apply at 0 + 1 + 10)
    assert outs[10].status == "awaiting_approval"
    assert outs[11].status == "fallback"
    assert outs[11].target_speed_mps < CRUISE - 2.0
    # the late plan is never executed
    assert all(outs[s].target_lane == 1 for s in range(1, 25))
    assert agent.counters.late_decisions == 1 and agent.counters.plans_started == 0


def test_plan_that_reaches_the_goal_ends_in_cruising_without_new_requests(mk):
    agent = _agent(mk, goal=ReachLaneGoal(lane=2))
    one_lane = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=CRUISE, hold_s=4.0),))
    _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=3, plan=one_lane))
    for step in range(1, 60):  # the plan runs over steps 3..42
        out = _tick(agent, _alone(mk, step, lane=1 if step < 10 else 2))
        assert out.request is None
    assert out.status == "cruising" and out.target_lane == 2
    assert agent.counters.plans_completed == 1 and agent.counters.fallbacks == 0


def test_plan_past_its_horizon_with_the_goal_unmet_falls_back(mk):
    agent = _agent(mk, goal=ReachLaneGoal(lane=2))
    one_lane = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=CRUISE, hold_s=1.0),))
    _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=3, plan=one_lane))
    outs = {step: _tick(agent, _alone(mk, step, lane=1)) for step in range(1, 25)}  # never gets across
    assert outs[12].status == "executing"
    assert outs[13].status == "fallback" and outs[13].target_lane == 1
    assert agent.counters.horizon_overruns == 1
    assert outs[23].request is not None  # retry after the back-off


def test_a_plan_short_of_the_goal_is_followed_up_before_it_ends(mk):
    agent = _agent(mk)
    yield_only = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=9.0, hold_s=3.0),))
    _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("PLAN", "run:V1:0", decided_step=1, effective_step=5, plan=yield_only))
    outs = {step: _tick(agent, _alone(mk, step)) for step in range(1, 27)}
    requests = [s for s, o in outs.items() if o.request is not None]
    assert requests == [25]  # 1.0 s before the plan's end at step 35
    assert outs[25].status == "awaiting_approval" and outs[25].target_speed_mps == pytest.approx(9.0)
    assert agent.counters.fallbacks == 0


def test_stale_and_foreign_decisions_are_ignored(mk):
    agent = _agent(mk)
    plan = _tick(agent, _alone(mk, 0)).request.plan
    agent.on_decision(mk.decision("ACK", "run:V1:99", decided_step=1, effective_step=3, plan=plan))
    agent.on_decision(mk.decision("ACK", "run:V1:0", run_id="other", decided_step=1, effective_step=3, plan=plan))
    assert agent.counters.stale_decisions == 2
    assert agent.pending_request_needing_reply(2) == "run:V1:0"


def test_reset_starts_a_clean_run(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    agent.reset("run2")
    assert agent.pending_request_id is None and agent.counters.requests == 0
    out = _tick(agent, _alone(mk, 0))
    assert out.request.request_id == "run2:V1:0"


def test_on_tick_before_reset_is_an_error(mk):
    agent = MindAgent("V1", RIGHTMOST, mk.road4, 0.1)
    with pytest.raises(RuntimeError):
        _tick(agent, _alone(mk, 0))


def test_fallback_ends_once_the_goal_is_met_and_nothing_is_left_to_ask(mk):
    agent = _agent(mk, goal=ReachLaneGoal(lane=2))
    one_lane = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=CRUISE, hold_s=1.0),))
    _tick(agent, _alone(mk, 0))
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=3, plan=one_lane))
    outs = {step: _tick(agent, _alone(mk, step, lane=1 if step < 14 else 2)) for step in range(1, 30)}
    assert outs[13].status == "fallback"  # overran by a step
    assert outs[22].status == "fallback"  # still within the back-off
    assert outs[23].status == "cruising" and outs[23].request is None
    assert outs[29].target_speed_mps == pytest.approx(CRUISE)


# --- direct proposals, exact execution of revised plans, arbiter loss, fcfs retries ---------------------------------


def test_the_proposal_is_direct_even_with_a_neighbour_alongside(mk):
    # S1 start: V2 is 6 m behind in Lane 2; the vehicle does not negotiate locally, the arbiter does
    agent = _agent(mk)
    out = agent.on_tick(mk.obs("V1", mk.s1()), 0, 0.0)
    assert [p.target_lane for p in out.request.plan.primitives] == [2, 3, 4, 4]
    assert all(p.speed_mps == pytest.approx(CRUISE) for p in out.request.plan.primitives)
    assert (out.target_lane, out.status) == (1, "awaiting_approval")  # nothing moves before the answer


def test_a_revised_plan_with_hold_and_speed_changes_is_executed_exactly(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    revised = Plan(
        primitives=(
            PlanPrimitive(target_lane=1, speed_mps=13.5, hold_s=1.5),  # speed up in the own lane first
            PlanPrimitive(target_lane=1, speed_mps=8.0, hold_s=0.7),  # then a yield phase
            PlanPrimitive(target_lane=2, speed_mps=8.0, hold_s=2.5),
            PlanPrimitive(target_lane=2, speed_mps=10.0, hold_s=2.0),
        )
    )
    agent.on_decision(mk.decision("PLAN", "run:V1:0", decided_step=1, effective_step=8, latency_s=0.69, plan=revised))
    # a slower car 60 m ahead in Lane 1 would make the cruise governor (1.5 s) ease off; the approved plan is
    # executed as is: the plan governor (the arbiter's 0.8 s headway) only acts on a leader that close
    def obs(step, ahead_m=60.0):
        x = 56.0 + CRUISE * step * 0.1
        lane = 1 if step <= 30 else 2  # the change the plan starts at step 30 is under way from the next step
        return mk.obs("V1", [mk.bsm("V1", x, lane, step=step), mk.bsm("L", x + ahead_m, 1, 9.0, step=step)],
                      step=step)

    outs = {step: _tick(agent, obs(step)) for step in range(1, 75)}
    expected = {8: (1, 13.5), 22: (1, 13.5), 23: (1, 8.0), 29: (1, 8.0), 30: (2, 8.0), 54: (2, 8.0), 55: (2, 10.0),
                74: (2, 10.0)}
    for step, (lane, speed) in expected.items():
        assert (outs[step].target_lane, outs[step].target_speed_mps, outs[step].status) == (lane, speed, "executing")
    assert outs[7].status == "awaiting_approval" and outs[7].target_lane == 1


def test_an_approved_plan_follows_a_leader_that_drives_slower_than_the_arbiter_predicted(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    plan = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=13.5, hold_s=3.0),))
    agent.on_decision(mk.decision("PLAN", "run:V1:0", decided_step=1, effective_step=8, latency_s=0.69, plan=plan))

    def obs(step):
        x = 56.0 + CRUISE * step * 0.1  # 15 m behind a car at 9 m/s: closing at the plan's 13.5 would reach it
        return mk.obs("V1", [mk.bsm("V1", x, 1, step=step), mk.bsm("L", x + 15.0, 1, 9.0, step=step)], step=step)

    outs = {step: _tick(agent, obs(step)) for step in range(1, 20)}
    assert outs[10].status == "executing" and outs[10].target_lane == 1
    assert outs[10].target_speed_mps < 9.0  # the plan's lane, the leader's pace (and less, to open the headway)


def test_arbiter_lost_during_a_plan_falls_back_at_once_and_retries(mk):
    agent = _agent(mk, retry_backoff_s=1.0)
    plan = _tick(agent, _alone(mk, 0)).request.plan
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=4, plan=plan))
    for step in range(1, 10):
        assert _tick(agent, _alone(mk, step)).status in ("awaiting_approval", "executing")
    assert agent.executor is not None
    assert agent.on_arbiter_lost(_alone(mk, 10), 10) is True
    outs = {step: _tick(agent, _alone(mk, step)) for step in range(10, 25)}
    assert agent.counters.arbiter_losses == 1 and agent.counters.plans_aborted == 1 and agent.counters.fallbacks == 1
    assert all(outs[s].status == "fallback" and outs[s].target_lane == 1 for s in range(10, 20))
    assert outs[10].target_speed_mps == pytest.approx(CRUISE - FALLBACK_SLOWDOWN_MPS)
    assert [s for s, o in outs.items() if o.request is not None] == [20]  # retry after the back-off


def test_arbiter_lost_with_a_request_pending_drops_it(mk):
    agent = _agent(mk)
    _tick(agent, _alone(mk, 0))
    assert agent.on_arbiter_lost(_alone(mk, 1), 1)
    assert agent.pending_request_id is None and agent.pending_request_needing_reply(2) is None
    assert _tick(agent, _alone(mk, 1)).status == "fallback"
    # a late answer to the dropped request changes nothing
    agent.on_decision(mk.decision("ACK", "run:V1:0", decided_step=1, effective_step=3, plan=Plan(
        primitives=(PlanPrimitive(target_lane=2, speed_mps=CRUISE, hold_s=2.5),))))
    assert _tick(agent, _alone(mk, 3)).status == "fallback" and agent.counters.stale_decisions == 1


def test_arbiter_lost_leaves_a_vehicle_alone_that_needs_nothing_from_it(mk):
    agent = _agent(mk, goal=KeepLaneGoal())
    _tick(agent, _alone(mk, 0))
    assert agent.on_arbiter_lost(_alone(mk, 1), 1) is False
    assert _tick(agent, _alone(mk, 1)).status == "cruising" and agent.counters.fallbacks == 0


def _nack_retry_delay(mk, seed: int, vehicle_id: str = "V1", jitter_s: float = 1.0) -> int:
    """Steps from a NACK taking effect to the next request, for one run seed."""
    agent = MindAgent(vehicle_id, RIGHTMOST, mk.road4, 0.1, retry_backoff_s=1.0, retry_jitter_s=jitter_s)
    agent.reset("run", seed)

    def obs(step):
        return mk.obs(vehicle_id, [mk.bsm(vehicle_id, 56.0 + CRUISE * step * 0.1, 1, step=step)], step=step)

    first = agent.on_tick(obs(0), 0, 0.0).request
    agent.on_decision(mk.decision("NACK", first.request_id, vehicle_id=vehicle_id, decided_step=1, effective_step=4))
    for step in range(1, 60):
        if agent.on_tick(obs(step), step, step * 0.1).request is not None:
            return step - 4
    raise AssertionError("no retry")


def test_fcfs_retry_back_off_is_jittered_and_deterministic_per_seed(mk):
    delays = [_nack_retry_delay(mk, seed) for seed in range(12)]
    assert delays == [_nack_retry_delay(mk, seed) for seed in range(12)]  # same seed, same retry
    assert all(10 <= d <= 20 for d in delays)  # back-off 1.0 s + jitter in [0, 1.0 s]
    assert len(set(delays)) > 3  # the seed really matters
    # two vehicles NACKed at the same step do not retry in lock-step (for most seeds)
    v2 = [_nack_retry_delay(mk, seed, "V2") for seed in range(12)]
    assert sum(a != b for a, b in zip(delays, v2, strict=True)) >= 8


def test_without_jitter_the_retry_is_the_plain_back_off(mk):
    assert {_nack_retry_delay(mk, seed, jitter_s=0.0) for seed in range(5)} == {10}


def test_fcfs_proposes_direct_first_and_opens_the_gap_locally_after_a_nack(mk):
    # An FCFS arbiter never revises: the same direct plan would be NACKed for ever while V2 stays alongside
    agent = MindAgent("V1", RIGHTMOST, mk.road4, 0.1, retry_jitter_s=1.0, open_gap_after_nack=True)
    agent.reset("run", 3)
    first = agent.on_tick(mk.obs("V1", mk.s1()), 0, 0.0).request
    assert first.plan.primitives[0].target_lane == 2  # direct
    agent.on_decision(mk.decision("NACK", first.request_id, decided_step=1, effective_step=4))
    retry = None
    for step in range(1, 40):
        out = agent.on_tick(mk.obs("V1", mk.s1(step), step=step), step, step * 0.1)
        retry = retry or out.request
    assert retry is not None
    opening = retry.plan.primitives[0]
    assert opening.target_lane == 1 and opening.speed_mps > CRUISE + 1.0  # speeds up past V2 before changing


def test_without_gap_seeking_the_retry_after_a_nack_is_the_direct_plan_again(mk):
    agent = _agent(mk)
    first = agent.on_tick(mk.obs("V1", mk.s1()), 0, 0.0).request
    agent.on_decision(mk.decision("NACK", first.request_id, decided_step=1, effective_step=4))
    retries = [agent.on_tick(mk.obs("V1", mk.s1(s), step=s), s, s * 0.1).request for s in range(1, 16)]
    (retry,) = [r for r in retries if r is not None]
    assert retry.step == 14 and retry.plan.primitives[0].target_lane == 2


def _retry_after_nack(mk, bsms, conflicts_with):
    agent = MindAgent("V1", RIGHTMOST, mk.road4, 0.1, seek_gap_after_nack=True)
    agent.reset("run", 0)
    first = agent.on_tick(mk.obs("V1", bsms(0)), 0, 0.0).request
    agent.on_decision(mk.decision("NACK", first.request_id, decided_step=1, effective_step=4,
                                  conflicts_with=conflicts_with))
    for step in range(1, 40):
        out = agent.on_tick(mk.obs("V1", bsms(step), step=step), step, step * 0.1)
        if out.request is not None:
            return agent, out.request
    raise AssertionError("no retry")


def test_mind_after_a_nack_asks_to_move_away_from_the_vehicle_it_named(mk):
    # V2 level-behind in the target lane (S1's start): speed up past it
    _, retry = _retry_after_nack(mk, mk.s1, ("V2",))
    (seek,) = retry.plan.primitives
    assert retry.intent.maneuver == "adjust_speed" and seek.target_lane == 1
    assert seek.speed_mps == pytest.approx(CRUISE + SPEED_ADJUST_MPS) and seek.hold_s == SEEK_HOLD_S
    # V2 ahead in the target lane: drop back behind it
    ahead = lambda step: [mk.bsm("V1", 56.0, 1, step=step), mk.bsm("V2", 64.0, 2, step=step)]  # noqa: E731
    _, retry = _retry_after_nack(mk, ahead, ("V2",))
    assert retry.plan.primitives[0].speed_mps == pytest.approx(CRUISE - SPEED_ADJUST_MPS)


def test_after_the_approved_speed_change_the_vehicle_asks_for_its_goal_again(mk):
    agent, retry = _retry_after_nack(mk, mk.s1, ("V2",))
    agent.on_decision(mk.decision("ACK", retry.request_id, decided_step=retry.step + 1,
                                  effective_step=retry.step + 4, plan=retry.plan))
    follow_up = None
    for step in range(retry.step + 1, retry.step + 40):
        out = agent.on_tick(mk.obs("V1", mk.s1(step), step=step), step, step * 0.1)
        follow_up = follow_up or out.request
    assert follow_up is not None and follow_up.plan.primitives[0].target_lane == 2  # goal-directed again
    # asked while the speed change still runs (REPLAN_LEAD_S before its end), so nothing is left unplanned
    assert follow_up.step < retry.step + 4 + round(SEEK_HOLD_S / 0.1)


def _between(mk, step: int) -> list:
    """V1 in Lane 1 with V2 level-behind and V3 8 m ahead in Lane 2, all at 40 km/h (moving together)."""
    dx = CRUISE * 0.1 * step
    return [mk.bsm("V1", 56.0 + dx, 1, step=step), mk.bsm("V2", 50.0 + dx, 2, step=step),
            mk.bsm("V3", 64.0 + dx, 2, step=step)]


def _next_request(mk, agent, after_step: int):
    for step in range(after_step + 1, after_step + 80):
        out = agent.on_tick(mk.obs("V1", _between(mk, step), step=step), step, step * 0.1)
        if out.request is not None:
            return out.request
    raise AssertionError("no request")


def _answer(mk, agent, request, kind, **kwargs):
    agent.on_decision(mk.decision(kind, request.request_id, decided_step=request.step + 1,
                                  effective_step=request.step + 4, **kwargs))


def _first_seek(mk):
    agent = MindAgent("V1", RIGHTMOST, mk.road4, 0.1, seek_gap_after_nack=True)
    agent.reset("run", 0)
    goal = agent.on_tick(mk.obs("V1", _between(mk, 0)), 0, 0.0).request
    _answer(mk, agent, goal, "NACK", conflicts_with=("V2",))  # the nearest named is level-behind: pull ahead
    seek = _next_request(mk, agent, 0)
    assert seek.intent.maneuver == "adjust_speed"
    assert seek.plan.primitives[0].speed_mps == pytest.approx(CRUISE + SPEED_ADJUST_MPS)
    return agent, seek


def test_later_nacks_of_the_same_goal_keep_the_seek_direction(mk):
    # Between a blocker behind and one ahead, "away from the nearest" would flip at every NACK and the vehicle
    # would dither in place (S4); the direction chosen at the first NACK stays until the goal is approved.
    agent, seek = _first_seek(mk)
    _answer(mk, agent, seek, "ACK", plan=seek.plan)
    goal = _next_request(mk, agent, seek.step)
    assert goal.intent.maneuver != "adjust_speed"  # goal-directed again
    _answer(mk, agent, goal, "NACK", conflicts_with=("V3",))  # now the nearest named is ahead
    again = _next_request(mk, agent, goal.step)
    assert again.plan.primitives[0].speed_mps == pytest.approx(CRUISE + SPEED_ADJUST_MPS)


@pytest.mark.parametrize("answer", ["PLAN", "NACK"])
def test_a_seek_the_arbiter_revises_or_refuses_turns_the_sweep_around(mk, answer):
    agent, seek = _first_seek(mk)
    revised = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=CRUISE - 2.0, hold_s=1.0), *seek.plan.primitives))
    # (a refused seek names V2, behind: "away from the nearest" alone would pull ahead again)
    _answer(mk, agent, seek, answer, **({"plan": revised} if answer == "PLAN" else {"conflicts_with": ("V2",)}))
    goal = _next_request(mk, agent, seek.step)
    if goal.intent.maneuver == "adjust_speed":  # a refused seek is followed by the next seek at once
        seek_after = goal
    else:
        _answer(mk, agent, goal, "NACK", conflicts_with=("V2",))  # behind: the first NACK's rule would pull ahead
        seek_after = _next_request(mk, agent, goal.step)
    assert seek_after.plan.primitives[0].speed_mps == pytest.approx(CRUISE - SPEED_ADJUST_MPS)


def _infeasible_steps(plan, start_speed_mps: float, accel_mps2: float = 3.0) -> list[str]:
    """The arbiter's feasibility rule (validator.plan_form_reasons), with no tolerance: each primitive's speed is
    within accel * hold of the one before, the first of the start speed."""
    bad, previous = [], start_speed_mps
    for i, p in enumerate(plan.primitives, start=1):
        if abs(p.speed_mps - previous) > accel_mps2 * p.hold_s + 1e-9:
            bad.append(f"primitive {i}: {previous:.2f} -> {p.speed_mps:.2f} m/s in {p.hold_s} s")
        previous = p.speed_mps
    return bad


def _stopped(mk, step: int) -> list:
    """V1 standing in Lane 1, V2 standing beside it in Lane 2 (the collapse's picture)."""
    return [mk.bsm("V1", 60.0, 1, speed_mps=0.0, step=step), mk.bsm("V2", 57.5, 2, speed_mps=0.0, step=step)]


def test_a_stopped_vehicle_proposes_a_ramp_it_can_drive_not_its_cruise_speed_at_once(mk):
    agent = MindAgent("V1", RIGHTMOST, mk.road4, 0.1, seek_gap_after_nack=True)
    agent.reset("run", 0)
    agent.on_tick(_alone(mk, 0), 0, 0.0)  # cruise speed = the first observed speed, 40 km/h
    agent.on_decision(mk.decision("NACK", "run:V1:0", decided_step=1, effective_step=4))
    requests = []
    for step in range(1, 200):
        out = agent.on_tick(mk.obs("V1", _stopped(mk, step), step=step), step, step * 0.1)
        if out.request is not None:
            requests.append(out.request)
            agent.on_decision(mk.decision("NACK", out.request.request_id, decided_step=step + 1,
                                          effective_step=step + 4, conflicts_with=("V2",)))
    assert len(requests) >= 5
    for request in requests:
        # from 0 m/s: at most accel * hold minus one step's worth of margin, never 13.84 m/s in 3 s
        assert _infeasible_steps(request.plan, 0.0) == [], request.plan
        assert _infeasible_steps(request.plan, 0.6) == []  # a step later the arbiter's BSM may show more
    assert any(r.plan.primitives[0].speed_mps > 0 for r in requests)  # it does ask to move off


def test_a_plan_that_is_drivable_already_is_proposed_unchanged(mk):
    agent = _agent(mk)
    request = _tick(agent, _alone(mk, 0)).request
    assert all(p.speed_mps == pytest.approx(CRUISE) for p in request.plan.primitives)


def test_a_plan_whose_lane_change_is_held_back_is_abandoned(mk):
    # Approved 1 -> 2 -> 3 -> 4, but the filter kept the vehicle in Lane 1 (someone close behind in Lane 2): by the
    # time the plan names Lane 3 its validated occupancy is fiction; the vehicle falls back and asks again.
    agent = _agent(mk)
    first = _tick(agent, _alone(mk, 0)).request
    plan = Plan(primitives=tuple(PlanPrimitive(target_lane=lane, speed_mps=CRUISE, hold_s=2.5) for lane in (2, 3, 4)))
    agent.on_decision(mk.decision("ACK", first.request_id, decided_step=1, effective_step=4, plan=plan))
    statuses = [_tick(agent, _alone(mk, step)).status for step in range(1, 40)]
    # the change to Lane 2 was due from step 4; still centred in Lane 1 a second later, the vehicle gives the plan
    # up at step 14 (before this rule it drove on until Lane 3 was due at step 29, two lanes short)
    assert statuses[12] == "executing"  # step 13
    assert statuses[13] == "fallback"  # step 14
    assert agent.counters.plans_abandoned == 1


def _directive(plan: Plan, effective_step: int, vehicle_id: str = "V1", run_id: str = "run"):
    from mindcavs_proto import Directive

    return Directive(
        directive_id=f"run:V2:5:yield:{vehicle_id}", run_id=run_id, vehicle_id=vehicle_id,
        caused_by_request_id="run:V2:5", caused_by_vehicle_id="V2", approved_plan=plan, decided_step=6,
        effective_step=effective_step, rationale="asked to yield to V2",
    )


def test_a_directive_is_executed_from_its_effective_step_and_not_before(mk):
    agent = _agent(mk, goal=KeepLaneGoal())
    slow = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=CRUISE - 2.0, hold_s=2.0),
                            PlanPrimitive(target_lane=1, speed_mps=CRUISE, hold_s=2.0)))
    for step in range(7):
        _tick(agent, _alone(mk, step))
    agent.on_directive(_directive(slow, effective_step=13))
    for step in range(7, 13):
        out = _tick(agent, _alone(mk, step))
        assert out.target_speed_mps == pytest.approx(CRUISE) and out.status == "cruising"
        assert agent.directive_in_force(step) is None
    out = _tick(agent, _alone(mk, 13))
    assert (out.target_lane, out.target_speed_mps, out.status) == (1, pytest.approx(CRUISE - 2.0), "executing")
    assert agent.directive_in_force(13) == "run:V2:5:yield:V1"
    assert agent.counters.directives == 1
    for step in range(14, 54):
        out = _tick(agent, _alone(mk, step))
    assert agent.directive_in_force(53) is None  # the yield is over (4 s from step 13)
    assert out.target_speed_mps == pytest.approx(CRUISE)


def test_a_directive_for_another_vehicle_or_run_is_ignored(mk):
    agent = _agent(mk, goal=KeepLaneGoal())
    slow = Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=CRUISE - 2.0, hold_s=2.0),))
    _tick(agent, _alone(mk, 0))
    agent.on_directive(_directive(slow, 2, vehicle_id="V9"))
    agent.on_directive(_directive(slow, 2, run_id="other"))
    out = _tick(agent, _alone(mk, 2))
    assert out.status == "cruising" and agent.counters.directives == 0


def test_a_scene_made_on_request_gives_the_request_observe_would_have_built(mk):
    from vehicle_agent.domain.perception import observe, scene_grid

    bsms = [*mk.s1(), mk.bsm("V3", 70.0, 3), mk.bsm("V4", 40.0, 1)]
    ego = bsms[0]
    with_grid, without = _agent(mk), _agent(mk)
    made = []

    def scene(obs):
        made.append(obs.step)
        return scene_grid(ego, obs.neighbours, mk.road4)

    requests = []
    for step in range(3):
        full = observe("V1", bsms, mk.road4, step, round(step * 0.1, 6))
        bare = observe("V1", bsms, mk.road4, step, round(step * 0.1, 6), with_scene=False)
        a = with_grid.on_tick(full, step, full.sim_time_s)
        b = without.on_tick(bare, step, bare.sim_time_s, scene=lambda o=bare: scene(o))
        assert a == b
        requests += [b.request] if b.request is not None else []
    assert made == [0] and len(requests) == 1  # only the step that sent a request paid for a grid
    assert any("x" in row for row in requests[0].observation.scene.rows)
