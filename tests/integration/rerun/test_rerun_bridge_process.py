"""`python -m rerun_bridge` as a real subprocess on a real router: a published run becomes a recording.

The test publishes a small synthetic run itself (Tick with RunInfo(S1) at step 0, ticks with BSMs,
Controls, one IntentRequest, two AuditRecords, the final tick), stops the bridge with SIGTERM and reads
recording.rrd back with rerun-sdk's own reader.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mindcavs_proto import AuditRecord, Control, IntentRequest, Keys, RunManifest, RunResult, Tick, bus
from rerun_bridge.node import READY_LINE, RECORDING_FILE
from rerun_bridge.readback import summarize
from rerun_bridge.synthetic import synthetic_run

WAIT_S = 60.0  # guard against a hung bridge, not a timing assertion


class BridgeProcess:
    """The bridge subprocess with its output collected line by line on a thread."""

    def __init__(self, endpoint: str, region: str, out_dir: Path, **settings: str) -> None:
        # A test's own settings (BRIDGE_<NAME>) win over these.
        env = {"BRIDGE_ZENOH_CONNECT": endpoint, "BRIDGE_REGION": region, "BRIDGE_OUT_DIR": str(out_dir),
               "BRIDGE_RERUN": "save", "BRIDGE_LOG_LEVEL": "DEBUG",
               **{f"BRIDGE_{name.upper()}": value for name, value in settings.items()}}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rerun_bridge"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.output: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, text: str) -> str:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"bridge exited ({self.proc.poll()}) before {text!r}:\n" + self.log())
            if text in line:
                return line
        raise AssertionError(f"no {text!r} from the bridge within {WAIT_S:.0f} s:\n" + self.log())

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=WAIT_S)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._reader.join(timeout=5)

    def log(self) -> str:
        return "\n".join(self.output)


@pytest.fixture
def bridge_process(zenoh_endpoint, zenoh_settings, tmp_path):
    started: list[BridgeProcess] = []

    def _start(**settings: str) -> BridgeProcess:
        bp = BridgeProcess(zenoh_endpoint, zenoh_settings.region, tmp_path / "out", **settings)
        started.append(bp)
        bp.wait_for(READY_LINE)
        return bp

    yield _start
    for bp in started:
        bp.stop()


def _wait_matching(publisher, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline:
            raise AssertionError(f"the bridge's {what} subscriber never reached the router")
        time.sleep(0.05)


def _key_for(keys: Keys, message) -> str:
    if isinstance(message, Tick):
        return keys.tick()
    if isinstance(message, Control):
        return keys.control(message.vehicle_id)
    if isinstance(message, IntentRequest):
        return keys.intent(message.vehicle_id)
    if isinstance(message, AuditRecord):
        return keys.audit(message.mec_id)
    raise TypeError(type(message))


def test_a_published_run_becomes_a_recording(bridge_process, zenoh_session, zenoh_settings, tmp_path):
    bridge = bridge_process()
    keys = Keys(zenoh_settings.region)
    run = synthetic_run(40)
    publishers = {}
    for key, what in ((keys.tick(), "tick"), (keys.control("V1"), "control"), (keys.control("V2"), "control"),
                      (keys.intent("V1"), "intent"), (keys.audit(run.audits[0].mec_id), "audit")):
        publishers[key] = zenoh_session.declare_publisher(key)
        _wait_matching(publishers[key], what)
    try:
        for message in run.in_order():
            publishers[_key_for(keys, message)].put(message.model_dump_json())
        # After the final tick the run stays open for its RunResult (none comes here): SIGTERM closes it.
        bridge.wait_for(f"run {run.run_id}: final tick at step {run.ticks[-1].step}")
        assert bridge.stop() == 0, bridge.log()
    finally:
        for publisher in publishers.values():
            publisher.undeclare()
    path = tmp_path / "out" / run.run_id / RECORDING_FILE
    assert f"closed {path}" in bridge.log()
    summary = summarize(path)
    assert {"V1", "V2"} <= summary.vehicles
    assert len(summary.decisions) == len(run.audits) == 2
    assert [level for _, level, _ in summary.decisions] == [r.kind for r in run.audits]
    assert summary.time_range["step"] == (run.ticks[0].step, run.ticks[-1].step)
    assert summary.time_range["sim_time"][0] == run.ticks[0].sim_time_s
    assert abs(summary.time_range["sim_time"][1] - run.ticks[-1].sim_time_s) < 1e-6


def test_sigterm_mid_run_leaves_a_readable_recording(bridge_process, zenoh_session, zenoh_settings, tmp_path):
    bridge = bridge_process()
    keys = Keys(zenoh_settings.region)
    run = synthetic_run(40)
    tick_pub = zenoh_session.declare_publisher(keys.tick())
    _wait_matching(tick_pub, "tick")
    try:
        for tick in run.ticks[:16]:
            tick_pub.put(tick.model_dump_json())
        bridge.wait_for(f"received Tick run={run.run_id} step=15")
        assert bridge.stop() == 0, bridge.log()
    finally:
        tick_pub.undeclare()
    summary = summarize(tmp_path / "out" / run.run_id / RECORDING_FILE)
    assert summary.time_range["step"] == (0, 15)
    assert summary.vehicles == {"V1", "V2"}
    assert summary.decisions == []


def test_the_bridge_announces_itself_and_closes_a_run_on_its_result(bridge_process, zenoh_session, zenoh_settings,
                                                                   tmp_path):
    bridge = bridge_process(linger_s="600")
    keys = Keys(zenoh_settings.region)
    token = keys.alive("rerun-bridge", "main")
    deadline = time.monotonic() + WAIT_S  # the launcher polls for the token the same way
    while token not in (alive := bus.alive_instances(zenoh_session, keys.alive_all("rerun-bridge"), timeout_s=1.0)):
        assert time.monotonic() < deadline, f"no liveliness token {token} (found {alive})"
    assert alive == {token}
    run = synthetic_run(30)
    manifest = RunManifest(run_id=run.run_id, scenario="S1", mode="mind", seed=0, dt_s=0.1, package_versions={},
                           config_hash="0" * 64, scenario_spec=run.info.scenario)
    tick_pub = zenoh_session.declare_publisher(keys.tick())
    _wait_matching(tick_pub, "tick")
    try:
        bus.publish(zenoh_session, keys.manifest(run.run_id), manifest)
        for tick in run.ticks:
            tick_pub.put(tick.model_dump_json())
        bridge.wait_for(f"run {run.run_id}: final tick")
        bus.publish(zenoh_session, keys.run_result(run.run_id), RunResult(
            run_id=run.run_id, scenario="S1", mode="mind", seed=0, completed=True, completion_time_s=3.0,
            gap_violations=0, unnecessary_braking=0, unnecessary_braking_windowed=0,
            decisions={"ACK": 0, "PLAN": 0, "NACK": 0}, steps=len(run.ticks)))
        bridge.wait_for(f"run {run.run_id}: closed")  # long before the 600 s linger
    finally:
        tick_pub.undeclare()
    assert bridge.stop() == 0
    summary = summarize(tmp_path / "out" / run.run_id / RECORDING_FILE)
    assert summary.time_range["step"] == (0, run.ticks[-1].step)


def _rerun_binary() -> str:
    import rerun_cli

    return str(Path(rerun_cli.__file__).with_name("rerun"))


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a streamed .rrd has none; it is read by a full scan
def test_connect_streams_the_same_recording_to_a_running_viewer(bridge_process, zenoh_session, zenoh_settings,
                                                                tmp_path, free_port):
    """A `rerun --save FILE` gRPC server stands in for a viewer: what it receives equals the saved file."""
    port = free_port()
    streamed = tmp_path / "streamed.rrd"
    viewer = subprocess.Popen([_rerun_binary(), "--port", str(port), "--save", str(streamed)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        bridge = bridge_process(rerun=f"connect=127.0.0.1:{port}")
        keys = Keys(zenoh_settings.region)
        run = synthetic_run(40)
        publishers = {k: zenoh_session.declare_publisher(k) for k in {_key_for(keys, m) for m in run.in_order()}}
        try:
            for publisher in publishers.values():
                _wait_matching(publisher, str(publisher.key_expr))
            for message in run.in_order():
                publishers[_key_for(keys, message)].put(message.model_dump_json())
            bridge.wait_for(f"run {run.run_id}: final tick")
            assert bridge.stop() == 0, bridge.log()  # closing flushes the stream to the viewer
        finally:
            for publisher in publishers.values():
                publisher.undeclare()
    finally:
        os.killpg(viewer.pid, signal.SIGINT)  # the saver finishes its file on Ctrl-C
        try:
            viewer.wait(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()
    saved = summarize(tmp_path / "out" / run.run_id / RECORDING_FILE)
    received = summarize(streamed)
    assert received.recording_id == saved.recording_id
    assert received.decisions == saved.decisions and len(saved.decisions) == len(run.audits)
    assert received.entities == saved.entities and received.time_range == saved.time_range
