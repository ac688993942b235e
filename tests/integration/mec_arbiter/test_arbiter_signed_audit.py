"""The arbiter with its key: every record goes out signed, checkpoints are published, and only acks signed by
cloud-audit drop spooled records (a forged ack drops nothing). A real arbiter process on a real router."""

from __future__ import annotations

import queue
import signal
import time

import pytest
from mindcavs_proto import Keys, RunResult, SignedAuditAck, SignedAuditRecord, SignedCheckpoint
from mindcavs_proto.bus import publish, subscribe
from mindcavs_proto.security import (
    Participant,
    Role,
    identity_files,
    issue_deployment,
    load_identity,
    load_signer,
    load_verifier,
    message_digest,
    record_digest,
)

from .conftest import MEC_ID, start_arbiter, stop, wait_alive
from .test_arbiter_spool import _ack, _play, _spooled, _until


def test_signed_records_checkpoints_and_only_genuine_acks_drop_records(
    zenoh_settings, zenoh_session, tmp_path, wire, s1_run
):
    keys_dir = tmp_path / "keys"
    issue_deployment(keys_dir, [Participant(MEC_ID, Role.MEC), Participant("cloud-audit", Role.CLOUD_AUDIT),
                                Participant("V1", Role.VEHICLE), Participant("V2", Role.VEHICLE),
                                Participant("sim-conductor", Role.CONDUCTOR)])
    players = {}
    for who in ("V1", "V2", "sim-conductor"):  # sign ticks and requests: the arbiter admits nothing unsigned
        files = identity_files(keys_dir, who)
        players[who] = load_identity(str(files.key_file), str(files.cert_file), str(files.trust_bundle))
    mine = identity_files(keys_dir, MEC_ID)
    verifier = load_verifier(mine.trust_bundle)
    cloud_files, vehicle_files = identity_files(keys_dir, "cloud-audit"), identity_files(keys_dir, "V1")
    cloud = load_signer(cloud_files.key_file, cloud_files.cert_file)
    vehicle = load_signer(vehicle_files.key_file, vehicle_files.cert_file)
    keys = Keys(zenoh_settings.region)
    records: queue.Queue = queue.Queue()
    checkpoints: queue.Queue = queue.Queue()
    subs = [
        subscribe(zenoh_session, keys.audit(MEC_ID), SignedAuditRecord, lambda m, _k: records.put(m)),
        subscribe(zenoh_session, keys.audit_checkpoint(MEC_ID), SignedCheckpoint, lambda m, _k: checkpoints.put(m)),
    ]
    state = tmp_path / "state"
    proc = start_arbiter(
        zenoh_settings, tmp_path / "arbiter.log", ARBITER_STATE_DIR=str(state), ARBITER_RESEND_INTERVAL_S="3600",
        ARBITER_KEY_FILE=str(mine.key_file), ARBITER_CERT_FILE=str(mine.cert_file),
        ARBITER_TRUST_BUNDLE=str(mine.trust_bundle), ARBITER_CHECKPOINT_EVERY_RECORDS="4",
    )
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        decided = _play(zenoh_session, keys, wire, s1_run, range(0, 4), first=True, identities=players)
        assert decided == 8
        signed = [records.get(timeout=20) for _ in range(decided)]
        for s in signed:
            assert verifier.verify("audit-record", record_digest(s.record.hash), s.envelope, s.record.mec_id)
            # one signature for the decision the vehicle verified (in _play) and for its record
            assert s.envelope.pair is not None and s.envelope.pair[1] == s.record.hash
        cp = checkpoints.get(timeout=20)  # every 4 records
        assert verifier.verify("audit-checkpoint", message_digest(cp.checkpoint), cp.envelope, MEC_ID)
        assert cp.checkpoint.seq in (3, 7) and cp.checkpoint.count == cp.checkpoint.seq + 1

        full = _ack(7)
        publish(zenoh_session, keys.audit_ack(MEC_ID), full)  # unsigned
        forged = SignedAuditAck(envelope=vehicle.sign("audit-ack", message_digest(full)), ack=full)
        publish(zenoh_session, keys.audit_ack(MEC_ID), forged)  # a vehicle's valid key, not cloud-audit's
        partial = _ack(1)
        publish(zenoh_session, keys.audit_ack(MEC_ID),
                SignedAuditAck(envelope=cloud.sign("audit-ack", message_digest(partial)), ack=partial))
        # Acks are applied in order: when the genuine partial one has been, the forged full ones were before it.
        _until(lambda: _spooled(state) == list(range(2, 8)), what="only the genuine ack to drop records")
        publish(zenoh_session, keys.audit_ack(MEC_ID),
                SignedAuditAck(envelope=cloud.sign("audit-ack", message_digest(full)), ack=full))
        _until(lambda: _spooled(state) == [], what="the genuine full ack to empty the spool")
    finally:
        assert stop(proc) == 0
    final = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            final = checkpoints.get(timeout=1)
        except queue.Empty:
            continue
        if final.checkpoint.final:
            break
    assert final is not None and final.checkpoint.final and final.checkpoint.seq == 7
    assert verifier.verify("audit-checkpoint", message_digest(final.checkpoint), final.envelope, MEC_ID)
    log = (tmp_path / "arbiter.log").read_text()
    assert "refused audit-ack signed by 'V1': not_permitted" in log
    assert "refused audit-ack signed by '?': unsigned" in log
    for sub in subs:
        sub.undeclare()


@pytest.mark.parametrize("end", ["result", "next run"])
def test_an_arbiter_restarted_after_a_runs_last_decision_still_publishes_its_final_checkpoint(
    zenoh_settings, zenoh_session, tmp_path, wire, s1_run, end
):
    """SIGKILL after the run's last decision, restart, then the run's result: the final checkpoint covers the
    head the restart recovered. Before, the restarted arbiter knew no head until it shipped a new record, so a
    run that decided nothing more had no final checkpoint and `/verify` said `no_final_checkpoint`.
    `end="next run"`: the run's result was published while the arbiter was down (missed); the next run's first
    tick ends the run for the arbiter, and its final checkpoint comes then."""
    keys_dir = tmp_path / "keys"
    issue_deployment(keys_dir, [Participant(MEC_ID, Role.MEC), Participant("V1", Role.VEHICLE),
                                Participant("V2", Role.VEHICLE), Participant("sim-conductor", Role.CONDUCTOR)])
    players = {}
    for who in ("V1", "V2", "sim-conductor"):
        files = identity_files(keys_dir, who)
        players[who] = load_identity(str(files.key_file), str(files.cert_file), str(files.trust_bundle))
    mine = identity_files(keys_dir, MEC_ID)
    verifier = load_verifier(mine.trust_bundle)
    keys = Keys(zenoh_settings.region)
    checkpoints: queue.Queue = queue.Queue()
    records: queue.Queue = queue.Queue()
    subs = [subscribe(zenoh_session, keys.audit_checkpoint(MEC_ID), SignedCheckpoint, lambda m, _k: checkpoints.put(m)),
            subscribe(zenoh_session, keys.audit(MEC_ID), SignedAuditRecord, lambda m, _k: records.put(m))]
    env = dict(ARBITER_STATE_DIR=str(tmp_path / "state"), ARBITER_KEY_FILE=str(mine.key_file),
               ARBITER_CERT_FILE=str(mine.cert_file), ARBITER_TRUST_BUNDLE=str(mine.trust_bundle),
               ARBITER_CHECKPOINT_EVERY_RECORDS="1000", ARBITER_CHECKPOINT_INTERVAL_S="3600")
    proc = start_arbiter(zenoh_settings, tmp_path / "arbiter.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, proc)
        assert _play(zenoh_session, keys, wire, s1_run, range(0, 2), first=True, identities=players) == 4
        assert [records.get(timeout=20).record.seq for _ in range(4)] == [0, 1, 2, 3]  # sealed and shipped
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        stop(proc)
    while not checkpoints.empty():
        checkpoints.get_nowait()  # only what the restarted process publishes counts below
    again = start_arbiter(zenoh_settings, tmp_path / "arbiter-2.log", **env)
    try:
        wait_alive(zenoh_session, keys, MEC_ID, again)
        if end == "result":
            result = RunResult(run_id=s1_run.run_id, scenario="S1", mode="mind", seed=11, completed=True,
                               completion_time_s=1.0, gap_violations=0, unnecessary_braking=0,
                               unnecessary_braking_windowed=0, decisions={"ACK": 0, "PLAN": 4, "NACK": 0}, steps=3)
            publish(zenoh_session, keys.run_result(s1_run.run_id), result,
                    identity=players["sim-conductor"], kind="run-result")
        else:
            next_run = s1_run.model_copy(update={"run_id": "it-run-2"})
            publish(zenoh_session, keys.tick(), wire.tick(next_run, 0, first=True),
                    identity=players["sim-conductor"], kind="tick")
        final = checkpoints.get(timeout=20)
    finally:
        stop(again)
        for sub in subs:
            sub.undeclare()
    assert final.checkpoint.final and final.checkpoint.run_id == s1_run.run_id
    assert final.checkpoint.seq == 3 and final.checkpoint.count == 4  # the four records decided before the kill
    assert verifier.verify("audit-checkpoint", message_digest(final.checkpoint), final.envelope, MEC_ID)
