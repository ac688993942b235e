"""The arbiter process: D survives a kill -9 (journal in ARBITER_STATE_DIR); a vehicle whose liveliness token
goes away loses its active plan."""

from __future__ import annotations

import signal
import time

from mindcavs_proto import ArbiterStatus, Keys
from mindcavs_proto.bus import declare_liveliness, publish, query

from .conftest import MEC_ID, start_arbiter, stop, wait_alive, wait_gone


def _status(session, keys: Keys) -> ArbiterStatus:
    status = query(session, keys.arbiter_status(), None, ArbiterStatus, timeout_s=5.0)
    assert status is not None, "no status reply"
    return status


def _until(predicate, timeout_s: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} not reached within {timeout_s} s")


def test_d_and_the_audit_chain_survive_a_killed_arbiter(zenoh_settings, zenoh_session, tmp_path, wire, spaced_run):
    keys = Keys(zenoh_settings.region)
    env = {"ARBITER_STATE_DIR": str(tmp_path / "state")}
    proc = start_arbiter(zenoh_settings, tmp_path / "first.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        decision, error = wire.ask(zenoh_session, keys, spaced_run, wire.request(spaced_run, "V1", (2, 3)), first=True)
        assert error is None and decision.kind == "ACK"
        assert _status(zenoh_session, keys).active_plans == 1
        proc.send_signal(signal.SIGKILL)  # no shutdown path at all
        proc.wait(timeout=10)
    finally:
        stop(proc)
    wait_gone(zenoh_session, keys, MEC_ID)  # else the dead process's token would pass for the new one's

    again = start_arbiter(zenoh_settings, tmp_path / "second.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, again)
        status = _status(zenoh_session, keys)
        assert status.run_id == spaced_run.run_id  # the run is known without its first tick
        assert status.active_plans == 1 and status.decisions["ACK"] == 1
        # The restored plan is in force: V2 asking for lane 2 right behind V1's path is decided against it.
        v2 = wire.request(spaced_run, "V2", (2, 3), step=2, request_id="V2-2")
        decision, error = wire.ask(zenoh_session, keys, spaced_run, v2)
        assert error is None
        log = (tmp_path / "second.log").read_text()
        assert "recovered run it-run-spaced: 1 active plan(s), audit chain at seq 1" in log
        assert _status(zenoh_session, keys).decisions[decision.kind] >= 1
    finally:
        assert stop(again) == 0


def test_vehicle_whose_liveliness_disappears_is_dropped_from_d(zenoh_session, arbiter_process, wire, spaced_run):
    arb = arbiter_process
    token = declare_liveliness(zenoh_session, arb.keys.alive("vehicle-agent", "V1"))
    try:
        publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 0, first=True))
        replies = wire.Replies()
        v1 = wire.request(spaced_run, "V1", (2, 3))
        replies.send(zenoh_session, arb.keys, v1)
        publish(zenoh_session, arb.keys.tick(), wire.tick(spaced_run, 1, requests_closed=(v1.request_id,)))
        _, decision, error = replies.get()
        assert error is None and decision.kind == "ACK"
        assert _status(zenoh_session, arb.keys).active_plans == 1
    finally:
        token.undeclare()
    _until(lambda: _status(zenoh_session, arb.keys).active_plans == 0, what="V1's plan dropped")
    assert "vehicle V1 is gone (liveliness)" in arb.log()


def test_an_arbiter_restarted_mid_run_keeps_deciding_that_run(zenoh_settings, zenoh_session, tmp_path, wire, s1_run):
    """Killed in the middle of a run, restarted while the run goes on: every later step is decided at once.

    Requests the dead process held, and requests sent while no arbiter was up, are listed by ticks the new
    process sees; it must not wait for them (they will never come): with a batch wait far longer than the
    replies' timeout, waiting for even one of them would leave the requests after the restart unanswered.
    """
    keys = Keys(zenoh_settings.region)
    env = {"ARBITER_STATE_DIR": str(tmp_path / "state"), "ARBITER_BATCH_WAIT_S": "600"}
    proc = start_arbiter(zenoh_settings, tmp_path / "first.log", **env)
    replies = wire.Replies()
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        publish(zenoh_session, keys.tick(), wire.tick(s1_run, 0, first=True))
        v1 = wire.request(s1_run, "V1", (2, 3))
        replies.send(zenoh_session, keys, v1)
        publish(zenoh_session, keys.tick(), wire.tick(s1_run, 1, requests_closed=(v1.request_id,)))
        _, decision, error = replies.get()
        assert error is None and decision.kind in ("ACK", "PLAN")
        held = wire.request(s1_run, "V2", (1,), step=1, request_id="V2-1")
        replies.send(zenoh_session, keys, held, timeout_s=2.0)  # held by the process about to die (or lost)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        stop(proc)
    wait_gone(zenoh_session, keys, MEC_ID)  # else the dead process's token would pass for the new one's
    # The run goes on without an arbiter: the step of the held request closes, another request goes unanswered.
    publish(zenoh_session, keys.tick(), wire.tick(s1_run, 2, requests_closed=("V2-1",)))
    lost = wire.request(s1_run, "V2", (1,), step=2, request_id="V2-2")
    replies.send(zenoh_session, keys, lost, timeout_s=0.5)
    publish(zenoh_session, keys.tick(), wire.tick(s1_run, 3, requests_closed=("V2-2",)))
    lost_ids = {replies.get()[0], replies.get()[0]}  # both time out (no arbiter): nobody answered them
    assert lost_ids == {"V2-1", "V2-2"}

    again = start_arbiter(zenoh_settings, tmp_path / "second.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, again)
        # The first tick the new process sees lists a request it never received (sent while nothing served).
        unseen = "V2-3"
        publish(zenoh_session, keys.tick(), wire.tick(s1_run, 4, requests_closed=(unseen,)))
        kinds = []
        for step in range(4, 9):
            request = wire.request(s1_run, "V2" if step % 2 else "V1", (2,), step=step, request_id=f"R-{step}")
            replies.send(zenoh_session, keys, request)
            publish(zenoh_session, keys.tick(), wire.tick(s1_run, step + 1, requests_closed=(request.request_id,)))
            request_id, decision, error = replies.get()
            assert error is None and request_id == request.request_id, (request_id, error)
            assert decision.run_id == s1_run.run_id and decision.decided_step == step + 1
            kinds.append(decision.kind)
        status = _status(zenoh_session, keys)
        assert status.run_id == s1_run.run_id
        assert sum(status.decisions.values()) == 1 + len(kinds)  # the first process's decision and these
    finally:
        assert stop(again) == 0
