"""Supervisor: one service stopped on its own (SIGTERM, then SIGKILL after the grace) while the others run."""

from __future__ import annotations

import sys
import time

from mindcavs.supervisor import ServiceSpec, Supervisor

SLEEPER = [sys.executable, "-c", "import time; time.sleep(60)"]
# ignores SIGTERM, so only the SIGKILL after the grace period ends it
STUBBORN = [sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(60)"]


def _wait_ready(path, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while "ready" not in (path.read_text() if path.exists() else ""):
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_stop_one_service_leaves_the_others_running(tmp_path):
    with Supervisor(tmp_path) as sup:
        sup.start(ServiceSpec("a", SLEEPER))
        sup.start(ServiceSpec("b", SLEEPER))
        sup.stop("a", grace_s=5)
        assert set(sup.pids()) == {"b"} and sup.wait_exit("b") is None
        sup.stop("missing", grace_s=1)  # not running: nothing happens
    assert sup.pids() == {}


def test_stop_kills_a_service_that_ignores_sigterm_after_the_grace(tmp_path):
    with Supervisor(tmp_path) as sup:
        sup.start(ServiceSpec("stubborn", STUBBORN))
        _wait_ready(tmp_path / "stubborn.log")
        started = time.monotonic()
        sup.stop("stubborn", grace_s=0.5)
        assert time.monotonic() - started >= 0.5
        assert any("stubborn did not stop within" in e for e in sup.events)


def test_stop_all_stops_the_oldest_child_last(tmp_path):
    # each child appends its name to a shared file when SIGTERM arrives, after its flush time (the router has
    # none: stopped together with the others, it would be first)
    order = tmp_path / "order.txt"
    child = ("import signal, sys, time\n"
             "def bye(*_):\n"
             "    time.sleep(float(sys.argv[2]))\n"
             f"    open({str(order)!r}, 'a').write(sys.argv[1] + '\\n'); sys.exit(0)\n"
             "signal.signal(signal.SIGTERM, bye)\n"
             "print('ready', flush=True)\n"
             "time.sleep(60)\n")
    with Supervisor(tmp_path) as sup:
        for name, flush_s in (("router", "0"), ("audit", "0.3"), ("agent", "0.3")):
            sup.start(ServiceSpec(name, [sys.executable, "-c", child, name, flush_s]))
        for name in ("router", "audit", "agent"):
            _wait_ready(tmp_path / f"{name}.log")
    lines = order.read_text().split()
    assert sorted(lines) == ["agent", "audit", "router"] and lines[-1] == "router"
