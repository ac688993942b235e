"""Never lost, arbiter side, over a real router with the arbiter as a real process and a fake cloud in the test:
records are spooled (committed before they are published) while no cloud-audit runs, an AuditAck drops what it
covers, and a reconnect (cloud-audit's liveliness token appearing) resends every unacknowledged record in seq
order, also from a restarted arbiter."""

from __future__ import annotations

import queue
import signal
import sqlite3
import time
from pathlib import Path

import zenoh
from mindcavs_proto import AuditAck, AuditRecord, Keys, SeqRange, decode
from mindcavs_proto.bus import Signed, declare_liveliness, publish, reply, subscribe
from mindcavs_proto.security import OPEN

from .conftest import MEC_ID, start_arbiter, stop, wait_alive, wait_gone

DYING_ARBITER = Path(__file__).with_name("arbiter_dying_after_first_reply.py")


def _until(predicate, timeout_s: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what} not reached within {timeout_s} s")


def _spooled(state_dir: Path) -> list[int]:
    path = state_dir / f"{MEC_ID}-spool.sqlite"
    if not path.is_file():
        return []
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
        return [seq for (seq,) in db.execute("SELECT seq FROM records ORDER BY seq")]


def _ack(highest: int, missing: tuple[tuple[int, int], ...] = ()) -> AuditAck:
    return AuditAck(
        mec_id=MEC_ID,
        stored_through_seq=(missing[0][0] - 1) if missing else highest,
        highest_seq=highest,
        missing=tuple(SeqRange(first=a, last=b) for a, b in missing),
        records=highest + 1 - sum(b - a + 1 for a, b in missing),
        wall_time_unix_s=time.time(),
    )


class Recorder:
    """The test's view of the audit key: every record as it arrives, and what the spool held at that moment."""

    def __init__(self, session, keys: Keys, state_dir: Path) -> None:
        self.records: queue.Queue[AuditRecord] = queue.Queue()
        self.unspooled: list[int] = []  # seqs that were published before they were in the spool (must stay empty)
        self.state_dir = state_dir
        self._sub = subscribe(session, keys.audit(MEC_ID), AuditRecord, self._on_record)

    def _on_record(self, record: AuditRecord, _key: str) -> None:
        if record.seq not in _spooled(self.state_dir):
            self.unspooled.append(record.seq)
        self.records.put(record)

    def take(self, n: int, timeout_s: float = 20.0) -> list[AuditRecord]:
        return [self.records.get(timeout=timeout_s) for _ in range(n)]

    def close(self) -> None:
        self._sub.undeclare()


def _play(session, keys: Keys, wire, run, steps: range, first: bool, identities=None) -> int:
    """Two requests per step (V1 and V2 keep asking to change lanes), each step closed by the next tick.

    `identities` (participant id -> Identity) signs ticks as the conductor and requests as their vehicles,
    for an arbiter that checks signatures.
    """
    replies = wire.Replies()
    ids = identities or {}
    conductor = ids.get("sim-conductor", OPEN)
    if first:
        publish(session, keys.tick(), wire.tick(run, steps.start, first=True), identity=conductor, kind="tick")
    decided = 0
    for step in steps:
        batch = [
            wire.request(run, "V1", (2,), step=step, request_id=f"V1-{step}"),
            wire.request(run, "V2", (1,), step=step, request_id=f"V2-{step}"),
        ]
        for request in batch:
            signed = Signed(ids.get(request.vehicle_id, OPEN), request_kind="request", reply_kind="decision")
            replies.send(session, keys, request, signed=signed)
        publish(session, keys.tick(), wire.tick(run, step + 1, requests_closed=tuple(r.request_id for r in batch)),
                identity=conductor, kind="tick")
        for _ in batch:
            _, decision, error = replies.get()
            assert error is None and decision is not None
            decided += 1
    return decided


def test_records_are_spooled_without_a_cloud_and_an_ack_drops_them(
    zenoh_settings, zenoh_session, tmp_path, wire, s1_run
):
    keys = Keys(zenoh_settings.region)
    state = tmp_path / "state"
    recorder = Recorder(zenoh_session, keys, state)
    proc = start_arbiter(
        zenoh_settings, tmp_path / "arbiter.log", ARBITER_STATE_DIR=str(state), ARBITER_RESEND_INTERVAL_S="3600"
    )
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        decided = _play(zenoh_session, keys, wire, s1_run, range(0, 4), first=True)
        published = recorder.take(decided)
        assert sorted(r.seq for r in published) == list(range(decided))
        assert recorder.unspooled == []  # every record was committed to the spool before it was published
        assert _spooled(state) == list(range(decided))  # nobody acknowledged anything: all kept

        # A fake cloud acknowledges 0..7 except 2..3 and 6: exactly those stay.
        publish(zenoh_session, keys.audit_ack(MEC_ID), _ack(7, ((2, 3), (6, 6))))
        _until(lambda: _spooled(state) == [2, 3, 6], what="the spool to keep exactly the missing records")
        # An ack of another MEC drops nothing; a later full ack empties the spool.
        publish(zenoh_session, keys.audit_ack("mec-other"), _ack(7).model_copy(update={"mec_id": "mec-other"}))
        publish(zenoh_session, keys.audit_ack(MEC_ID), _ack(7))
        _until(lambda: _spooled(state) == [], what="the spool to be empty")
    finally:
        assert stop(proc) == 0
        recorder.close()


def test_reconnect_resends_every_unacknowledged_record_in_seq_order_even_after_a_restart(
    zenoh_settings, zenoh_session, tmp_path, wire, s1_run
):
    keys = Keys(zenoh_settings.region)
    state = tmp_path / "state"
    env = {"ARBITER_STATE_DIR": str(state), "ARBITER_RESEND_INTERVAL_S": "3600"}
    recorder = Recorder(zenoh_session, keys, state)
    proc = start_arbiter(zenoh_settings, tmp_path / "first.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        decided = _play(zenoh_session, keys, wire, s1_run, range(0, 10), first=True)
        assert decided == 20
        recorder.take(decided)
        # The cloud had stored 0..14 but for 2..4 and 9 when it went away (its last published ack).
        publish(zenoh_session, keys.audit_ack(MEC_ID), _ack(14, ((2, 4), (9, 9))))
        _until(lambda: _spooled(state) == [2, 3, 4, 9, 15, 16, 17, 18, 19], what="the ack to be applied")
        proc.send_signal(signal.SIGKILL)  # what is unacknowledged must survive the arbiter too
        proc.wait(timeout=10)
    finally:
        stop(proc)
    wait_gone(zenoh_session, keys, MEC_ID)  # else the dead process's token would pass for the new one's

    again = start_arbiter(zenoh_settings, tmp_path / "second.log", **env)
    # The cloud comes back knowing a little more (15 and 16 arrived before it went away): asked on reconnect,
    # it says so, and those are not resent.
    current = _ack(16, ((2, 4), (9, 9)))

    def on_ack_query(query: zenoh.Query) -> None:
        reply(query, current)
        query.drop()

    queryable = zenoh_session.declare_queryable(keys.audit_ack(MEC_ID), on_ack_query)
    token = None
    try:
        wait_alive(zenoh_session, keys, MEC_ID, again)
        assert recorder.records.empty()  # no cloud alive: nothing is resent on its own
        token = declare_liveliness(zenoh_session, keys.alive("cloud-audit", "main"))  # the simulated reconnect
        _until(lambda: "resent 7 unacknowledged audit record(s) (reconnect)" in (tmp_path / "second.log").read_text())
        # A live decision after the resend pass went through the same publisher: when it arrives, all have.
        _play(zenoh_session, keys, wire, s1_run, range(10, 11), first=False)
        arrived = []
        while len(arrived) < 9:
            arrived.append(recorder.records.get(timeout=20.0))
        resent = [r.seq for r in arrived if r.seq < 20]
        assert resent == [2, 3, 4, 9, 17, 18, 19]  # every unacknowledged record, once, in seq order
        assert sorted(r.seq for r in arrived if r.seq >= 20) == [20, 21]  # the chain went on after the restart
        assert recorder.records.empty()
        resent_record = next(r for r in arrived if r.seq == 9)
        assert decode(AuditRecord, resent_record.model_dump_json()).hash == resent_record.hash
    finally:
        if token is not None:
            token.undeclare()
        queryable.undeclare()
        assert stop(again) == 0
        recorder.close()


def test_a_decision_the_vehicle_received_reaches_the_cloud_even_if_the_arbiter_dies_right_after_replying(
    zenoh_settings, zenoh_session, tmp_path, wire, spaced_run
):
    keys = Keys(zenoh_settings.region)
    state = tmp_path / "state"
    env = {"ARBITER_STATE_DIR": str(state), "ARBITER_RESEND_INTERVAL_S": "3600"}
    recorder = Recorder(zenoh_session, keys, state)
    dying = start_arbiter(zenoh_settings, tmp_path / "first.log", (str(DYING_ARBITER),), **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, dying)
        v1 = wire.request(spaced_run, "V1", (2, 3))
        decision, error = wire.ask(zenoh_session, keys, spaced_run, v1, first=True)
        assert error is None and decision.kind == "ACK"  # the vehicle holds this decision
        assert dying.wait(timeout=10) == 137  # the crash point: gone right after that reply
    finally:
        stop(dying)
    wait_gone(zenoh_session, keys, MEC_ID)
    assert recorder.records.empty()  # the dead process published no record

    again = start_arbiter(zenoh_settings, tmp_path / "second.log", **env)
    token = None
    try:
        wait_alive(zenoh_session, keys, MEC_ID, again)
        assert _spooled(state) == [0]  # the restart found the record in the journal and spooled it
        token = declare_liveliness(zenoh_session, keys.alive("cloud-audit", "main"))
        (resent,) = recorder.take(1)
        assert (resent.seq, resent.request_id, resent.kind) == (0, v1.request_id, "ACK")
        assert resent.approved_plan == decision.approved_plan
        # the chain goes on after it
        v2 = wire.request(spaced_run, "V2", (2,), step=2, request_id="V2-2")
        decision, error = wire.ask(zenoh_session, keys, spaced_run, v2)
        assert error is None and decision is not None
        (after,) = recorder.take(1)
        assert (after.seq, after.request_id, after.prev_hash) == (1, "V2-2", resent.hash)
        assert recorder.unspooled == []
    finally:
        if token is not None:
            token.undeclare()
        assert stop(again) == 0
        recorder.close()


def test_while_the_cloud_is_alive_unacknowledged_records_are_resent_periodically(
    zenoh_settings, zenoh_session, tmp_path, wire, spaced_run
):
    keys = Keys(zenoh_settings.region)
    state = tmp_path / "state"
    recorder = Recorder(zenoh_session, keys, state)
    token = declare_liveliness(zenoh_session, keys.alive("cloud-audit", "main"))  # alive, but never acknowledges
    proc = start_arbiter(
        zenoh_settings, tmp_path / "arbiter.log", ARBITER_STATE_DIR=str(state), ARBITER_RESEND_INTERVAL_S="0.3"
    )
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        decided = _play(zenoh_session, keys, wire, spaced_run, range(0, 2), first=True)
        seen: dict[int, int] = {}
        while len(seen) < decided or min(seen.values()) < 2:  # each record once live, then again by a resend
            record = recorder.records.get(timeout=20.0)
            seen[record.seq] = seen.get(record.seq, 0) + 1
        publish(zenoh_session, keys.audit_ack(MEC_ID), _ack(decided - 1))
        _until(lambda: _spooled(state) == [], what="the spool to be empty after the ack")
        assert "(periodic)" in (tmp_path / "arbiter.log").read_text()
    finally:
        token.undeclare()
        assert stop(proc) == 0
        recorder.close()
