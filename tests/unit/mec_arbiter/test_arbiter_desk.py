"""The step desk's batch protocol without Zenoh: held, early, late, unlisted, restart and run change."""

from __future__ import annotations

import logging

from mec_arbiter.domain.desk import RUN_CHANGED, RUN_FINAL, Collect, Decide, Held, Refuse, Reject, Report, StepDesk

from .conftest import plan, request, run_info, tick

PLAN = plan((1, 11.0, 2.0))


def desk() -> StepDesk[str]:
    return StepDesk(batch_wait_s=2.0, unknown_run_wait_s=1.0, unlisted_timeout_s=10.0, expiry_scan_interval_s=0.1)


def held(vehicle_id: str, step: int = 0, run_id: str = "r1", at_s: float = 0.0, request_id: str | None = None):
    """A request whose reply handle is just its name: the desk never looks into a handle."""
    req = request(vehicle_id, PLAN, 1, 0.0, step=step, run_id=run_id, request_id=request_id)
    return Held(f"query-{req.request_id}", req, at_s)


def started(run_id: str = "r1") -> StepDesk[str]:
    d = desk()
    assert d.start_run(run_id, 0) == []
    assert d.tick(tick(0, (), run=run_info(run_id), run_id=run_id), current=True) == []
    return d


def close_step(d: StepDesk[str], step: int, *request_ids: str, run_id: str = "r1", final: bool = False):
    """The tick of `step` lists `request_ids`; the wait is over at once (what a fake clock would do)."""
    (collect,) = d.tick(tick(step, (), run_id=run_id, requests_closed=request_ids, final=final), current=True)
    assert isinstance(collect, Collect)
    return collect, d.collected(collect)


def test_a_request_is_held_until_a_tick_lists_it_then_decided_in_the_ticks_order():
    d = started()
    a, b = held("V1"), held("V2")
    assert d.receive(a) == [] and d.receive(b) == []
    collect, actions = close_step(d, 1, b.request.request_id, a.request.request_id)
    assert collect.wait_s == 2.0
    assert actions == [Decide(1, (b, a))]
    assert d.held == ()


def test_a_listed_request_still_in_flight_is_waited_for_and_then_joins_the_batch():
    d = started()
    (collect,) = d.tick(tick(1, (), requests_closed=("V1-0",)), current=True)
    assert d.missing(collect) == ["V1-0"]
    late_but_in_time = held("V1")
    assert d.receive(late_but_in_time) == []
    assert d.missing(collect) == []
    assert d.collected(collect) == [Decide(1, (late_but_in_time,))]


def test_a_request_arriving_after_its_batch_was_decided_is_rejected_as_late():
    d = started()
    _, actions = close_step(d, 1, "V1-0")
    assert [type(a) for a in actions] == [Report]
    assert actions[0].level == logging.WARNING and "V1-0" in actions[0].message
    late = held("V1")
    assert d.receive(late) == [Reject(late, "arrived after its batch was decided at step 1", 1)]


def test_a_request_no_tick_lists_is_rejected_after_the_unlisted_timeout():
    d = started()
    unlisted = held("V1", at_s=5.0)
    d.receive(unlisted)
    assert d.expire(15.0) == []  # exactly the timeout: not yet
    assert d.expire(15.2) == [Reject(unlisted, "no tick listed the request within 10.0 s", 0)]
    assert d.held == ()


def test_expiry_looks_again_only_after_its_scan_interval():
    d = started()
    d.expire(100.0)
    d.receive(held("V1", at_s=0.0))
    assert d.expire(100.05) == []  # within the scan interval: not looked at
    assert len(d.expire(100.1)) == 1


def test_a_request_of_a_run_not_started_waits_for_the_runs_first_tick():
    d = started("r1")
    early = held("V1", run_id="r2")
    assert d.receive(early) == []
    assert d.early == (early,)
    assert d.start_run("r2", 0) == []
    assert d.held == (early,)
    _, actions = close_step(d, 1, early.request.request_id, run_id="r2")
    assert actions == [Decide(1, (early,))]


def test_a_request_of_a_run_that_never_starts_is_refused_unknown_run():
    d = started()
    early = held("V1", run_id="r9", at_s=0.0)
    d.receive(early)
    assert d.expire(1.5) == [Refuse(early, "unknown_run", "no run 'r9' is known to this arbiter", "unknown_run")]
    assert d.early == ()


def test_a_request_of_a_run_that_is_over_is_refused_unknown_run():
    d = started("r1")
    d.start_run("r2", 0)
    old = held("V1", run_id="r1")
    assert d.receive(old) == [Refuse(old, "unknown_run", "run 'r1' is over", "unknown_run")]


def test_a_duplicate_request_id_is_refused_and_the_first_stays_held():
    d = started()
    first = held("V1")
    d.receive(first)
    again = held("V1")
    assert d.receive(again) == [Refuse(again, "malformed_request", "duplicate request id 'V1-0'", "duplicate")]
    assert d.held == (first,)


def test_a_run_change_rejects_what_the_old_run_still_held_at_its_last_step():
    d = started("r1")
    d.tick(tick(7, (), run_id="r1"), current=True)
    pending = held("V1", step=6)
    d.receive(pending)
    assert d.start_run("r2", 0) == [Reject(pending, RUN_CHANGED, 7)]
    assert d.held == () and d.run_id == "r2"


def test_the_final_tick_decides_its_batch_then_rejects_what_no_tick_listed():
    d = started()
    listed, unlisted = held("V1"), held("V2")
    d.receive(listed)
    d.receive(unlisted)
    _, actions = close_step(d, 3, listed.request.request_id, final=True)
    assert actions == [Decide(3, (listed,)), Reject(unlisted, RUN_FINAL, 3)]


def test_a_final_tick_listing_nothing_rejects_what_is_held():
    d = started()
    pending = held("V1")
    d.receive(pending)
    assert d.tick(tick(3, (), final=True), current=True) == [Reject(pending, RUN_FINAL, 3)]


def test_after_a_restart_requests_of_steps_before_the_first_tick_seen_are_not_waited_for():
    d = desk()
    d.resume("r1", last_step=40)  # the journal of the previous process
    d.receive(held("V2", step=41, request_id="V2-41"))
    (collect,) = d.tick(tick(42, (), requests_closed=("V1-41", "V2-41")), current=True)
    assert collect.wait_s == 0.0  # step 41 opened before this process saw a tick: V1-41 went elsewhere
    actions = d.collected(collect)
    assert isinstance(actions[0], Report) and actions[0].level == logging.INFO and "restart" in actions[0].message
    assert [type(a) for a in actions] == [Report, Decide]
    (collect,) = d.tick(tick(43, (), requests_closed=("V1-42",)), current=True)
    assert collect.wait_s == 2.0  # step 42 opened in this process: its requests are waited for


def test_ticks_of_an_unknown_run_are_reported_once_then_only_at_debug():
    d = started("r1")
    first = d.tick(tick(5, (), run_id="rx"), current=False)
    again = d.tick(tick(6, (), run_id="rx"), current=False)
    assert [a.level for a in first] == [logging.WARNING] and "'rx'" in first[0].message
    assert [a.level for a in again] == [logging.DEBUG]


def test_close_hands_back_everything_still_waiting():
    d = started("r1")
    a, b = held("V1"), held("V2", run_id="r2")
    d.receive(a)
    d.receive(b)
    assert d.close() == [a, b]
    assert d.held == () and d.early == ()
