"""The conductor lists a batch's directives in the tick after next, once the arbiter's notice is in (bounded wait)."""

from __future__ import annotations

import threading

from mindcavs_proto import BatchDecided, Directive, Plan, PlanPrimitive
from sim_conductor.node import Conductor, _StepControls


def _bare_conductor(timeout_s: float) -> Conductor:
    # only the notice bookkeeping: no session is needed for it
    conductor = object.__new__(Conductor)
    conductor._cond = threading.Condition()
    conductor._notices = {}
    conductor._stop = threading.Event()
    conductor._batch_notice_timeout_s = timeout_s
    conductor._notices_lost = False
    conductor._region_names = ()
    conductor._controls = _StepControls(run_id="r", step=5)  # the notice of step 4 comes while step 5 is armed
    conductor.refusals = {}
    conductor._offenders = set()
    return conductor


def _directive(run_id: str) -> Directive:
    return Directive(
        directive_id="r:V2:4:yield:V3", run_id=run_id, vehicle_id="V3", caused_by_request_id="r:V2:4",
        caused_by_vehicle_id="V2", approved_plan=Plan(primitives=(PlanPrimitive(target_lane=1, speed_mps=10.0,
        hold_s=2.0),)), decided_step=5, effective_step=12, rationale="asked to yield to V2",
    )


def test_the_directives_of_the_awaited_batch_are_returned_once_its_notice_arrives() -> None:
    conductor = _bare_conductor(5.0)
    notice = BatchDecided(run_id="r", mec_id="mec-1", step=4, directives=(_directive("r"),))
    threading.Timer(0.05, conductor._on_notice, args=(notice, "k")).start()
    assert conductor._await_notice("r", 4) == notice.directives
    assert conductor._notices == {}


def test_with_two_regions_the_batch_waits_for_both_arbiters_and_lists_their_directives_in_mec_order() -> None:
    conductor = _bare_conductor(0.3)
    conductor._region_names = ("r1", "r2")
    late = BatchDecided(run_id="r", mec_id="mec-r2", step=4, directives=(_directive("r"),))
    early = BatchDecided(run_id="r", mec_id="mec-r1", step=4,
                         directives=(_directive("r").model_copy(update={"directive_id": "r:V1:4:yield:V9"}),))
    conductor._on_notice(late, "k")
    assert conductor._await_notice("r", 4) == ()  # one of two arbiters announced: the wait runs out
    conductor._notices_lost = False
    conductor._on_notice(late, "k")
    threading.Timer(0.05, conductor._on_notice, args=(early, "k")).start()
    assert conductor._await_notice("r", 4) == early.directives + late.directives
    assert conductor._notices == {}


def test_an_older_or_other_run_notice_is_not_taken_for_the_awaited_one() -> None:
    conductor = _bare_conductor(0.2)
    conductor._on_notice(BatchDecided(run_id="old", mec_id="m", step=4, directives=(_directive("old"),)), "k")
    conductor._on_notice(BatchDecided(run_id="r", mec_id="m", step=3, directives=(_directive("r"),)), "k")
    assert conductor._await_notice("r", 4) == ()  # timed out (logged): no directives listed


def test_a_frame_names_the_directive_a_vehicle_executes_and_nothing_otherwise() -> None:
    from mindcavs_proto import Control, VehicleTelemetry
    from sim_conductor.node import _directive_fields

    vehicle = VehicleTelemetry(vehicle_id="V3", x_m=1.0, y_m=0.0, speed_mps=10.0, lane=1, heading_rad=0.0)
    assert "directive_id" not in vehicle.model_dump_json()
    control = Control(run_id="r", vehicle_id="V3", step=12, target_lane=1, target_speed_mps=10.0,
                      directive_id="r:V2:4:yield:V3", directive_complied=False)
    stamped = vehicle.model_copy(update=_directive_fields(control))
    assert '"directive_id":"r:V2:4:yield:V3"' in stamped.model_dump_json()
    assert '"directive_complied":false' in stamped.model_dump_json()
    assert _directive_fields(None) == {}


def test_after_a_lost_notice_the_conductor_waits_again_only_once_a_notice_arrives() -> None:
    conductor = _bare_conductor(0.2)
    assert conductor._await_notice("r", 4) == ()  # the arbiter is down: timed out once
    assert conductor._notices_lost
    conductor._batch_notice_timeout_s = 3600.0  # were it to wait again, this test would never end
    assert conductor._await_notice("r", 5) == ()
    notice = BatchDecided(run_id="r", mec_id="m", step=6, directives=(_directive("r"),))
    conductor._controls = _StepControls(run_id="r", step=7)
    conductor._on_notice(notice, "k")
    assert conductor._await_notice("r", 6) == notice.directives


def test_notices_of_other_runs_or_far_steps_are_dropped_and_counted_not_kept() -> None:
    conductor = _bare_conductor(0.2)
    for step in range(6, 1006):  # a flood of notices of steps no tick has reached
        conductor._on_notice(BatchDecided(run_id="r", mec_id="rogue", step=step, directives=()), "k")
    conductor._on_notice(BatchDecided(run_id="other", mec_id="rogue", step=4, directives=()), "k")
    conductor._on_notice(BatchDecided(run_id="r", mec_id="rogue", step=1, directives=()), "k")  # 4 behind
    assert conductor._notices == {}
    assert conductor.refusals == {"notice_outside_window": 1002}


def _with_arbiter(conductor: Conductor, hold_timeout_s: float) -> Conductor:
    conductor._arbiter_tokens = {"alive/mec-arbiter/mec-1"}
    conductor._arbiter_hold_timeout_s = hold_timeout_s
    return conductor


def _liveliness(conductor: Conductor, alive: bool) -> None:
    with conductor._cond:
        (conductor._arbiter_tokens.add if alive else conductor._arbiter_tokens.discard)("alive/mec-arbiter/mec-1")
        conductor._cond.notify_all()


def test_an_arbiter_that_dies_during_the_notice_wait_holds_the_clock_and_the_notice_waits_afresh(caplog) -> None:
    """It died after deciding the batch but before its notice, and restarted faster than the notice timeout:
    the wait must hold while it is gone and then give the restarted arbiter the whole timeout again."""
    conductor = _with_arbiter(_bare_conductor(0.6), hold_timeout_s=30.0)
    notice = BatchDecided(run_id="r", mec_id="mec-1", step=4, directives=(_directive("r"),))
    threading.Timer(0.1, _liveliness, args=(conductor, False)).start()
    threading.Timer(0.9, _liveliness, args=(conductor, True)).start()  # gone for 0.8 s: longer than the timeout
    threading.Timer(1.3, conductor._on_notice, args=(notice, "k")).start()  # 0.4 s after it is back
    assert conductor._await_notice("r", 4, hold=True) == notice.directives
    assert "holding the clock" in caplog.text and "resumes" in caplog.text


def test_without_hold_the_notice_wait_runs_out_while_the_arbiter_is_gone() -> None:
    conductor = _with_arbiter(_bare_conductor(0.3), hold_timeout_s=30.0)
    threading.Timer(0.05, _liveliness, args=(conductor, False)).start()
    assert conductor._await_notice("r", 4) == () and conductor._notices_lost


def test_an_arbiter_that_never_comes_back_ends_the_hold_and_the_wait() -> None:
    conductor = _with_arbiter(_bare_conductor(30.0), hold_timeout_s=0.3)
    threading.Timer(0.05, _liveliness, args=(conductor, False)).start()
    assert conductor._await_notice("r", 4, hold=True) == () and conductor._notices_lost
