"""Audit backfill: what the conductor published for the store (manifests, telemetry, results) is sent again when
cloud-audit comes back, so a run that overlapped an audit outage can still be inspected from the store alone."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh
from mindcavs_proto import Keys

log = logging.getLogger("sim_conductor.backfill")

# Runs of this invocation kept for resending; older ones are only in their run folders (telemetry.jsonl).
KEPT_RUNS = 20
WAIT_FOR_AUDIT_S = 15.0  # [s] at the end, how long a conductor waits for a cloud-audit that is down


@dataclass(frozen=True)
class _Sent:
    key: str
    payload: bytes
    encoding: str | None
    attachment: bytes | None = None  # the conductor's envelope, resent as it was signed


class AuditBackfill:
    """Remembers the store-bound messages of the last KEPT_RUNS runs; resends them in order on audit reconnect.

    The store ignores what it already has (one manifest, one frame per step), so resending everything is safe.
    A resend is due when cloud-audit appears after something was published while it was not alive (gone, or
    not yet seen); it runs on its own thread and never holds up the lockstep.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, kept_runs: int = KEPT_RUNS) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._runs: deque[tuple[str, list[_Sent]]] = deque(maxlen=kept_runs)
        self._alive = False  # cloud-audit's liveliness token is present now
        self._seen_alive = False  # it was present at some point of this invocation
        self._missed = False  # something was published while it was not alive
        self._resend_wanted = threading.Event()
        self._closing = threading.Event()
        self.resent = 0
        self._thread = threading.Thread(target=self._resend_loop, name="audit-backfill", daemon=True)
        self._thread.start()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_all("cloud-audit"), self._on_audit_liveliness, history=True
        )

    def put(
        self, run_id: str, key: str, payload: bytes, encoding: str | None = None, attachment: bytes | None = None
    ) -> None:
        """Publish one store-bound message (BLOCK: the router must not drop it) and remember it."""
        sent = _Sent(key, payload, encoding, attachment)
        with self._lock:
            if not self._runs or self._runs[-1][0] != run_id:
                self._runs.append((run_id, []))
            self._runs[-1][1].append(sent)
            if not self._alive:
                self._missed = True
        self._put(sent)

    def _put(self, sent: _Sent) -> None:
        kwargs = {"encoding": sent.encoding} if sent.encoding else {}
        self._session.put(sent.key, sent.payload, congestion_control=zenoh.CongestionControl.BLOCK,
                          attachment=sent.attachment, **kwargs)

    def _on_audit_liveliness(self, sample: zenoh.Sample) -> None:  # zenoh thread: record and signal only
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if self._missed:
                    self._resend_wanted.set()
                self._alive = self._seen_alive = True
                self._missed = False
            else:
                self._alive = False

    def _resend_loop(self) -> None:
        while True:
            if not self._resend_wanted.wait(timeout=0.2):
                if self._closing.is_set():
                    return
                continue
            self._resend_wanted.clear()
            with self._lock:
                backlog = [(run_id, list(sent)) for run_id, sent in self._runs]
            count = 0
            for _run_id, messages in backlog:
                for sent in messages:
                    self._put(sent)
                    count += 1
            self.resent += count
            log.info("cloud-audit is back: resent %d manifest / telemetry / result message(s) of %d run(s)",
                     count, len(backlog))

    def close(self, wait_for_audit_s: float = WAIT_FOR_AUDIT_S) -> None:
        """Finish any resend; if cloud-audit went down and missed something, wait up to `wait_for_audit_s` for it."""
        with self._lock:
            down = self._missed and self._seen_alive
        if down:
            log.warning("cloud-audit is down: waiting up to %.0f s for it, to resend this invocation's runs",
                        wait_for_audit_s)
            deadline = time.monotonic() + wait_for_audit_s
            while time.monotonic() < deadline:
                with self._lock:
                    if self._alive:
                        break
                time.sleep(0.1)
            else:
                log.error("cloud-audit did not come back: the store lacks some telemetry (the run folders have it)")
        self._closing.set()
        self._thread.join(timeout=30.0)
        self._sub.undeclare()
