"""Audit backfill over a real router: what was published while cloud-audit was gone is sent again when it is back."""

from __future__ import annotations

import threading
import time

from mindcavs_proto import Keys
from mindcavs_proto.bus import declare_liveliness, open_session
from sim_conductor.backfill import AuditBackfill


def _wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def test_messages_published_during_an_outage_are_resent_on_reconnect(zenoh_settings):
    keys = Keys(zenoh_settings.region)
    received: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    with open_session(zenoh_settings) as conductor, open_session(zenoh_settings) as audit:
        def on_sample(sample):
            with lock:
                received.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

        sub = audit.declare_subscriber(keys.telemetry(), on_sample)
        token = declare_liveliness(audit, keys.alive("cloud-audit", "main"))
        backfill = AuditBackfill(conductor, keys)
        try:
            time.sleep(0.3)  # the liveliness history reaches the backfill: audit alive
            backfill.put("r1", keys.telemetry("r1"), b"frame-0")
            _wait(lambda: len(received) == 1)
            token.undeclare()  # cloud-audit gone ...
            time.sleep(0.3)
            backfill.put("r1", keys.telemetry("r1"), b"frame-1")  # ... and it misses this one
            backfill.put("r2", keys.telemetry("r2"), b"frame-0")
            time.sleep(0.2)
            assert backfill.resent == 0
            token = declare_liveliness(audit, keys.alive("cloud-audit", "main"))  # back
            _wait(lambda: backfill.resent == 3)
            _wait(lambda: len(received) == 3 + 3)
            with lock:
                payloads = [p for _, p in received]
            assert payloads[-3:] == [b"frame-0", b"frame-1", b"frame-0"]  # everything, in the order sent
        finally:
            backfill.close(wait_for_audit_s=0.0)
            token.undeclare()
            sub.undeclare()


def test_close_waits_for_an_audit_that_went_down_and_then_resends(zenoh_settings):
    keys = Keys(zenoh_settings.region)
    with open_session(zenoh_settings) as conductor, open_session(zenoh_settings) as audit:
        got = threading.Event()
        sub = audit.declare_subscriber(keys.run_result("r1"), lambda _s: got.set())
        token = declare_liveliness(audit, keys.alive("cloud-audit", "main"))
        backfill = AuditBackfill(conductor, keys)
        time.sleep(0.3)
        token.undeclare()
        time.sleep(0.3)
        backfill.put("r1", keys.run_result("r1"), b"result")
        got.clear()  # only the resend counts
        tokens = []  # a token that is not referenced is undeclared at once
        comes_back = threading.Timer(1.0, lambda: tokens.append(declare_liveliness(audit, keys.alive("cloud-audit",
                                                                                                   "main"))))
        comes_back.start()
        started = time.monotonic()
        backfill.close(wait_for_audit_s=10.0)
        assert 0.8 < time.monotonic() - started < 10.0
        assert backfill.resent == 1 and got.wait(5.0)
        comes_back.join()
        tokens[0].undeclare()
        sub.undeclare()


def test_close_does_not_wait_when_no_audit_was_ever_seen(zenoh_settings):
    keys = Keys(zenoh_settings.region)
    with open_session(zenoh_settings) as conductor:
        backfill = AuditBackfill(conductor, keys)
        backfill.put("r1", keys.manifest("r1"), b"manifest")
        started = time.monotonic()
        backfill.close(wait_for_audit_s=10.0)
        assert time.monotonic() - started < 2.0 and backfill.resent == 0
