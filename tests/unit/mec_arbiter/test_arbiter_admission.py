"""Admission of requests without Zenoh: tick window, key/body vehicle, emergency permission, caps, unlisted budget."""

from __future__ import annotations

from mec_arbiter.domain.admission import (
    EMERGENCY_NOT_PERMITTED,
    STEP_OUTSIDE_WINDOW,
    STEPS_AHEAD_ON_ARRIVAL,
    TOO_MANY_HELD,
    UNKNOWN_VEHICLE,
    UNLISTED_RATE,
    VEHICLE_MISMATCH,
    Refusals,
    RunAdmission,
    ScenarioEmergencyPermission,
    UnlistedBudget,
    key_mismatch,
    step_outside_window,
)
from mec_arbiter.domain.desk import MAX_HELD_PER_VEHICLE, Decide, Drop, Held, Refuse, Reject, StepDesk
from mindcavs_proto import load_scenario

from .conftest import plan, request, run_info, tick

PLAN = plan((1, 11.0, 2.0))


def _emergency_run(vehicle_id: str = "V1"):
    spec = load_scenario("S1")
    vehicles = tuple(
        v.model_copy(update={"priority_class": "emergency"}) if v.vehicle_id == vehicle_id else v
        for v in spec.vehicles
    )
    return run_info(scenario=spec.model_copy(update={"vehicles": vehicles}))


def _held(vehicle_id="V1", step=0, key=None, request_id=None, emergency=False, at_s=0.0):
    req = request(vehicle_id, PLAN, 1, 0.0, step=step, request_id=request_id, emergency=emergency)
    return Held(f"q-{req.request_id}", req, at_s, key if key is not None else vehicle_id)


def _desk(budget: UnlistedBudget | None = None, run=None) -> StepDesk[str]:
    d = StepDesk(batch_wait_s=2.0, unknown_run_wait_s=1.0, unlisted_timeout_s=10.0, expiry_scan_interval_s=0.0,
                 unlisted_budget=budget)
    run = run or run_info()
    assert d.start_run("r1", 0, RunAdmission.of(run)) == []
    assert d.tick(tick(0, (), run=run), current=True) == []
    return d


def test_the_step_window_is_the_last_tick_two_behind_one_ahead():
    req = request("V1", PLAN, 1, 0.0, step=10)
    assert step_outside_window(req, 10) is None and step_outside_window(req, 12) is None
    assert step_outside_window(req, 9) is None
    assert step_outside_window(req, 13).reason == STEP_OUTSIDE_WINDOW
    assert step_outside_window(request("V1", PLAN, 1, 0.0, step=10**7), 10).reason == STEP_OUTSIDE_WINDOW


def test_a_body_naming_another_vehicle_than_its_key_is_a_mismatch():
    req = request("V1", PLAN, 1, 0.0)
    assert key_mismatch(req, "V1") is None and key_mismatch(req, None) is None
    refusal = key_mismatch(req, "V2")
    assert refusal.reason == VEHICLE_MISMATCH and refusal.code == "refused"


def test_emergency_class_only_where_the_scenario_declares_it_and_the_port_can_be_replaced():
    claim = request("V1", PLAN, 1, 0.0, emergency=True)
    assert RunAdmission.of(run_info()).refusal(claim).reason == EMERGENCY_NOT_PERMITTED
    assert RunAdmission.of(_emergency_run()).refusal(claim) is None
    assert ScenarioEmergencyPermission.of(_emergency_run()).vehicle_ids == frozenset({"V1"})

    class Certificates:  # what a certificate check will plug in: the one port
        def may_use_emergency(self, vehicle_id: str) -> bool:
            return vehicle_id == "V1"

    assert RunAdmission.of(run_info(), Certificates()).refusal(claim) is None
    assert RunAdmission.of(run_info()).refusal(request("V9", PLAN, 1, 0.0)).reason == UNKNOWN_VEHICLE


def test_refusals_are_counted_always_and_reported_once_per_offender_and_reason():
    r = Refusals(max_offenders=2)
    assert r.count("a", "V1") is True
    assert r.count("a", "V1") is False
    assert r.count("b", "V1") is True
    assert r.count("a", "V2") is True  # beyond the memory: one "too many" report
    assert r.count("a", "V3") is False
    assert r.as_dict() == {"a": 4, "b": 1}


def test_the_unlisted_budget_is_a_per_vehicle_bucket_refilled_in_sim_steps():
    b = UnlistedBudget(burst=2, refill_steps=10)
    assert [b.take("V1", 0) for _ in range(3)] == [True, True, False]
    assert b.take("V2", 0) is True  # per vehicle
    assert b.take("V1", 5) is False
    assert b.take("V1", 10) is True  # one refilled over 10 steps
    assert b.take("V1", 10) is False


def test_the_desk_refuses_at_receive_what_the_run_does_not_admit():
    d = _desk()
    cases = {
        VEHICLE_MISMATCH: _held("V1", key="V2", request_id="a"),
        STEP_OUTSIDE_WINDOW: _held("V1", step=10**7, request_id="b"),
        EMERGENCY_NOT_PERMITTED: _held("V1", emergency=True, request_id="c"),
        UNKNOWN_VEHICLE: _held("V9", request_id="d"),
    }
    for reason, h in cases.items():
        (action,) = d.receive(h)
        assert isinstance(action, Refuse) and action.reason == reason and action.code == "refused", (reason, action)
    assert d.held == ()


def test_early_requests_are_admitted_when_their_run_starts():
    d = StepDesk(batch_wait_s=2.0, unknown_run_wait_s=1.0, unlisted_timeout_s=10.0, expiry_scan_interval_s=0.0)
    ok, claim = _held("V1", request_id="ok"), _held("V2", emergency=True, request_id="claim")
    assert d.receive(ok) == [] and d.receive(claim) == []  # run r1 not started yet: early
    actions = d.start_run("r1", 0, RunAdmission.of(run_info()))
    assert [(type(a), getattr(a, "reason", None)) for a in actions] == [(Refuse, EMERGENCY_NOT_PERMITTED)]
    assert d.held == (ok,)


def test_a_listed_request_far_from_its_batch_step_is_refused_not_decided():
    d = StepDesk(batch_wait_s=2.0, unknown_run_wait_s=1.0, unlisted_timeout_s=10.0, expiry_scan_interval_s=0.0)
    d.resume("r1", last_step=0)  # no tick seen by this process: the receive-time window is not known yet
    huge = _held("V1", step=10**7, request_id="huge")
    assert d.receive(huge) == []
    good = _held("V2", step=4, request_id="good")
    assert d.receive(good) == []
    (collect,) = d.tick(tick(5, (), requests_closed=("huge", "good")), current=True)
    actions = d.collected(collect)
    assert [type(a) for a in actions] == [Refuse, Decide]
    assert actions[0].reason == STEP_OUTSIDE_WINDOW and actions[1] == Decide(5, (good,))


def test_one_vehicle_cannot_hold_more_than_the_cap():
    d = _desk()
    for i in range(MAX_HELD_PER_VEHICLE):
        assert d.receive(_held("V1", request_id=f"r{i}")) == []
    (action,) = d.receive(_held("V1", request_id="one-more"))
    assert isinstance(action, Refuse) and action.reason == TOO_MANY_HELD
    assert d.receive(_held("V2", request_id="other")) == []  # another vehicle is not affected


def test_unlisted_requests_are_sealed_within_the_vehicles_budget_and_refused_beyond():
    d = _desk(UnlistedBudget(burst=2, refill_steps=50))
    for i in range(5):
        d.receive(_held("V1", request_id=f"u{i}"))
    actions = d.expire(100.0)
    assert [type(a) for a in actions] == [Reject, Reject, Refuse, Refuse, Refuse]
    assert all(a.reason == UNLISTED_RATE for a in actions[2:])


def test_a_tick_of_a_declared_outage_drops_its_batch_and_whatever_of_it_comes_later():
    d = _desk()
    here = _held("V1", request_id="here")
    assert d.receive(here) == []
    actions = d.tick(tick(1, (), requests_closed=("here", "later"), arbiter_unreachable=True), current=True)
    assert actions == [Drop(here)]
    later = _held("V2", request_id="later", step=0)
    assert d.receive(later) == [Drop(later)]
    assert d.held == ()


def test_a_request_ahead_of_a_lagging_tick_stream_is_held_and_decided_when_its_tick_lists_it():
    """This process's last tick can lag the vehicles' (its tick subscriber starved on a loaded machine): a
    request of step 5 arriving while the desk has seen only tick 0 is a genuine one. Before, it was refused at
    receive (window [0, 1]), so the run's outcome depended on the machine's load."""
    d = _desk()
    ahead = _held("V1", step=5, request_id="ahead")
    assert d.receive(ahead) == []  # held, not refused
    for k in range(1, 6):
        assert d.tick(tick(k, ()), current=True) == []
    (collect,) = d.tick(tick(6, (), requests_closed=("ahead",)), current=True)
    assert d.collected(collect) == [Decide(6, (ahead,))]
    far = _held("V2", step=6 + STEPS_AHEAD_ON_ARRIVAL + 1, request_id="far")
    (action,) = d.receive(far)  # beyond any lag: no request of this run's clock, refused at once
    assert isinstance(action, Refuse) and action.reason == STEP_OUTSIDE_WINDOW
