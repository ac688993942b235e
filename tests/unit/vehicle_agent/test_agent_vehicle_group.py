"""Vehicle groups: hosted vehicles run in turn on one thread, in a fixed order, against one reply deadline."""

from __future__ import annotations

import threading
import time

from vehicle_agent.host import VehicleGroup, worker_thread_count
from vehicle_agent.settings import AgentSettings


class _Node:
    def __init__(self, vehicle_id: str, log: list, wait_s: float = 0.0) -> None:
        self.vehicle_id, self._log, self._wait_s = vehicle_id, log, wait_s
        self.finished = threading.Event()

    def handle(self, tick, reply_deadline=None) -> None:
        # a vehicle whose reply never comes waits until the deadline, as AgentNode._apply_replies does
        if self._wait_s:
            time.sleep(max(0.0, min(self._wait_s, reply_deadline - time.monotonic())))
        self._log.append((tick, self.vehicle_id, reply_deadline, threading.current_thread().name))

    def finish(self) -> None:
        self.finished.set()


def test_a_group_runs_its_vehicles_in_order_on_one_thread_and_finishes_them():
    log: list = []
    nodes = [_Node(v, log) for v in ("V1", "V2", "V3")]
    group = VehicleGroup(nodes, reply_wait_s=2.0, name="agents-test")
    for tick in (0, 1):
        group.deliver(tick)
    group.stop()
    group.join(timeout_s=5)
    assert [(t, v) for t, v, _, _ in log] == [(0, "V1"), (0, "V2"), (0, "V3"), (1, "V1"), (1, "V2"), (1, "V3")]
    assert {name for *_, name in log} == {"agents-test"}
    assert all(n.finished.is_set() for n in nodes)
    for tick in (0, 1):  # one deadline per tick, shared by the group
        assert len({d for t, _, d, _ in log if t == tick}) == 1


def test_vehicles_that_all_wait_for_replies_wait_once_per_tick_not_once_each():
    log: list = []
    nodes = [_Node(f"V{k}", log, wait_s=10.0) for k in range(1, 5)]  # no reply ever comes
    group = VehicleGroup(nodes, reply_wait_s=0.3, name="agents-wait")
    started = time.monotonic()
    group.deliver(0)
    group.stop()
    group.join(timeout_s=5)
    assert len(log) == 4
    assert time.monotonic() - started < 0.3 * 2  # four waits of 0.3 s each would be 1.2 s


def test_how_many_threads_host_the_vehicles():
    assert worker_thread_count(AgentSettings(vehicle_id="V1")) == 0  # one vehicle: its own thread, as always
    assert worker_thread_count(AgentSettings(vehicles="V1,V2")) == 2
    assert worker_thread_count(AgentSettings(vehicles=",".join(f"V{k}" for k in range(1, 26)))) == 4
    assert worker_thread_count(AgentSettings(vehicles="V1,V2,V3", worker_threads=0)) == 0
