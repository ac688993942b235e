"""Helpers of the security tests: raw queries as an attacker sends them, an arbiter's RSS and status."""

from __future__ import annotations

import threading
import time

from mindcavs_proto import ArbiterStatus, Decision, ErrorReply, Keys, bus
from mindcavs_proto.codec import ENCODING, DecodeError, decode


class RawQuery:
    """A `get` with raw bytes on any key, answered in the background (decisions come after the closing tick)."""

    def __init__(self, session, key: str, payload: bytes, timeout_s: float = 10.0) -> None:
        self.result: tuple[str, object] | None = None
        self._thread = threading.Thread(target=self._run, args=(session, key, payload, timeout_s))
        self._thread.start()

    def _run(self, session, key, payload, timeout_s):
        for reply in session.get(key, payload=payload, encoding=ENCODING, timeout=timeout_s):
            if reply.ok is not None:
                self.result = ("decision", decode(Decision, reply.ok.payload.to_bytes()))
            else:
                raw = reply.err.payload.to_bytes()
                try:
                    self.result = ("error", decode(ErrorReply, raw))
                except DecodeError:
                    self.result = ("error", ErrorReply(code="internal_error", message=raw.decode("utf-8", "replace")))
            return

    def wait(self, timeout_s: float = 20.0):
        self._thread.join(timeout_s)
        assert self.result is not None, "no reply at all"
        return self.result


def rss_mb(pid: int) -> float:
    """Resident set size of `pid` in MB (Linux /proc)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for {pid}")


def status(session, keys: Keys, run_id: str | None = None) -> ArbiterStatus:
    key = keys.arbiter_status() + (f"?run_id={run_id}" if run_id else "")
    for _ in range(20):
        answer = bus.query(session, key, None, ArbiterStatus, timeout_s=3.0)
        if answer is not None:
            return answer
        time.sleep(0.2)
    raise AssertionError("the arbiter did not answer its status query")
