"""Rerun bridge: subscribes to a region's ticks, controls, intents, audit records and manifests on Zenoh, and
writes one recording per run to `<out_dir>/<run_id>/recording.rrd` (optionally streaming it to a viewer).

It only listens: it publishes nothing and nobody waits for it, so it cannot slow or change a run. Zenoh
callbacks only put decoded messages on a queue; one worker (the main thread) does all the Rerun logging.
A run starts with the Tick that carries `run` (step 0) and ends with its final Tick. Its recording is
closed once its final tick, the conductor's RunResult and every decision that result counts have arrived (they
come on separate keys, in any order), `BRIDGE_LINGER_S` seconds after
the final tick if no RunResult comes, at SIGTERM / SIGINT (after recording what is still arriving for
open runs, bounded), or when the same run id starts again.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import resource
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mindcavs_proto import (
    AuditRecord,
    Control,
    IntentRequest,
    Keys,
    RunInfo,
    RunManifest,
    RunResult,
    SignedAuditRecord,
    Tick,
    bus,
    compute_hash,
    last_chunk,
)
from mindcavs_proto.keys import SERVICES
from mindcavs_proto.security import Identity, Reason, SecurityError, load_identity, record_digest
from mindcavs_proto.settings import load_settings

from .settings import DEFAULT_LINGER_S, BridgeSettings
from .sink import SinkSpec

log = logging.getLogger("rerun_bridge")

READY_LINE = "rerun-bridge ready"
RECORDING_FILE = "recording.rrd"
SERVICE_NAME = "rerun-bridge"  # liveliness service name, declared only once proto's SERVICES knows it
# At SIGTERM a niced bridge may still be behind the wire: it keeps recording until every open run has
# ended, or nothing arrived for STOP_DRAIN_IDLE_S (a run cut off mid-way never ends), or STOP_DRAIN_MAX_S.
STOP_DRAIN_IDLE_S = 1.0
STOP_DRAIN_MAX_S = 10.0
STREAM_FLUSH_TIMEOUT_S = 3.0
# Messages of a run whose first tick has not arrived yet (another subscription was faster) wait this long, and
# at most this many per run, for it; at most EARLY_KEEP_RUNS such runs are kept.
EARLY_KEEP_S = 10.0
EARLY_KEEP_MESSAGES = 10_000
EARLY_KEEP_RUNS = 8  # [s] bound on waiting for a viewer when closing a streamed recording
_STOP = object()


@dataclass
class _LiveRun:
    """One run being recorded."""

    info: RunInfo
    path: Path
    rec: Any
    recorder: Any
    pending: Tick | None = None
    statuses: dict[int, dict[str, str]] = field(default_factory=dict)
    last_status: dict[str, str] = field(default_factory=dict)
    finished_at: float | None = None  # monotonic time of the final tick
    expected_decisions: int | None = None  # from the run's RunResult, once it has arrived


class Bridge:
    """Turns the wire messages of runs into recordings; not thread-safe (feed it from one thread)."""

    def __init__(
        self, out_dir: Path, sink: SinkSpec, *, linger_s: float = DEFAULT_LINGER_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.out_dir = out_dir
        self.sink = sink
        self.linger_s = linger_s
        self._clock = clock
        self._runs: dict[str, _LiveRun] = {}
        self._manifests: dict[str, RunManifest] = {}
        self._ignored: set[str] = set()
        self._closed_ids: set[str] = set()
        self._early: dict[str, tuple[float, list[Any]]] = {}  # run id -> (first seen, messages before its start)
        self.closed: list[Path] = []

    # --- dispatch ------------------------------------------------------------------------------

    def handle(self, message: Any) -> None:
        """Route one decoded message."""
        log.debug("received %s run=%s step=%s", type(message).__name__, getattr(message, "run_id", None),
                  getattr(message, "step", None))
        if isinstance(message, Tick):
            self._on_tick(message)
        elif isinstance(message, Control):
            self._on_control(message)
        elif isinstance(message, IntentRequest):
            self._on_intent(message)
        elif isinstance(message, AuditRecord):
            self._on_audit(message)
        elif isinstance(message, RunResult):
            run = self._runs.get(message.run_id)
            if run is not None:
                run.expected_decisions = sum(message.decisions.values())
                self._close_if_complete(message.run_id)
        elif isinstance(message, RunManifest):
            self._manifests[message.run_id] = message
            while len(self._manifests) > 64:  # keep the few recent ones a run may still ask for
                self._manifests.pop(next(iter(self._manifests)))

    def _run(self, run_id: str, what: str, message: Any) -> _LiveRun | None:
        """The live run of a message; a message of a run not started yet is kept for when its first tick comes.

        Separate subscriptions deliver in any order, so an audit record or control of step 1 can arrive before
        tick 0 (which starts the run); such messages wait EARLY_KEEP_S for it (bounded in number)."""
        run = self._runs.get(run_id)
        if run is not None:
            return run
        if run_id in self._closed_ids:
            if run_id not in self._ignored:
                self._ignored.add(run_id)
                log.warning("%s of run %s, which is closed: not recorded", what, run_id)
            return None
        early = self._early.setdefault(run_id, (self._clock(), []))[1]
        if len(early) < EARLY_KEEP_MESSAGES:
            early.append(message)
        while len(self._early) > EARLY_KEEP_RUNS:
            self._drop_early(next(iter(self._early)))
        return None

    def _drop_early(self, run_id: str) -> None:
        _, messages = self._early.pop(run_id)
        log.warning("%d message(s) of run %s, whose first tick was not seen: not recorded", len(messages), run_id)

    def _on_tick(self, tick: Tick) -> None:
        self._record_tick(tick)
        if tick.run is not None:  # what came before the run's first tick goes in now, in arrival order
            for message in self._early.pop(tick.run_id, (0.0, []))[1]:
                self.handle(message)

    def _record_tick(self, tick: Tick) -> None:
        if tick.run is not None:
            self._start(tick.run)
        run = self._run(tick.run_id, "tick", tick)
        if run is None or run.finished_at is not None:
            return
        if run.pending is not None:
            self._flush_frame(run, run.pending)
        run.pending = tick
        if tick.final:
            self._flush_frame(run, tick)
            run.pending = None
            run.recorder.end(tick.step)
            run.finished_at = self._clock()
            log.info("run %s: final tick at step %d", tick.run_id, tick.step)
            if self.linger_s <= 0:
                self._close(tick.run_id)
            else:
                self._close_if_complete(tick.run_id)

    def _on_control(self, control: Control) -> None:
        run = self._run(control.run_id, "control", control)
        if run is None:
            return
        run.statuses.setdefault(control.step, {})[control.vehicle_id] = control.status
        run.recorder.status(control.vehicle_id, control.step, control.status)

    def _on_intent(self, request: IntentRequest) -> None:
        from .content import Proposal

        run = self._run(request.run_id, "intent", request)
        if run is None:
            return
        run.recorder.proposal(Proposal(request.vehicle_id, request.request_id, request.step, request.sim_time_s,
                                       request.plan, request.observation))

    def _on_audit(self, record: AuditRecord) -> None:
        run = self._run(record.run_id, "audit record", record)
        if run is None:
            return
        run.recorder.decision(record)
        self._close_if_complete(record.run_id)

    # --- runs ----------------------------------------------------------------------------------

    def _start(self, info: RunInfo) -> None:
        from .content import RunRecorder, open_recording

        if info.run_id in self._runs:
            log.warning("run %s started again: its previous recording is closed and replaced", info.run_id)
            self._close(info.run_id)
        self._ignored.discard(info.run_id)
        self._closed_ids.discard(info.run_id)
        run_dir = self.out_dir / info.run_id
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / RECORDING_FILE
        rec = open_recording(info.run_id, self.sink.sinks(path), info.scenario)
        recorder = RunRecorder(rec, info.run_id, info.scenario, mode=info.mode, seed=info.seed,
                               manifest=self._manifests.get(info.run_id))
        self._runs[info.run_id] = _LiveRun(info=info, path=path, rec=rec, recorder=recorder)
        log.info("run %s: recording to %s%s", info.run_id, path,
                 f" and {self.sink.url}" if self.sink.url else "")

    def _flush_frame(self, run: _LiveRun, tick: Tick) -> None:
        statuses = dict(run.last_status)
        statuses.update(run.statuses.pop(tick.step, {}))
        for old in [s for s in run.statuses if s < tick.step]:
            del run.statuses[old]
        run.last_status = statuses
        run.recorder.frame(tick.step, tick.sim_time_s, tick.bsms, statuses)

    def _close_if_complete(self, run_id: str) -> None:
        """Close once the final tick and the RunResult are in and so is every decision the result counts.

        Messages on different keys can arrive in any order (separate subscriptions, a niced process under load),
        so the RunResult alone does not mean the last ticks and audit records are in."""
        run = self._runs.get(run_id)
        if (run is not None and run.finished_at is not None and run.expected_decisions is not None
                and run.recorder.decisions >= run.expected_decisions):
            self._close(run_id)

    def _close(self, run_id: str) -> None:
        run = self._runs.pop(run_id)
        if run.pending is not None:  # stopped mid-run: keep the last frame seen
            self._flush_frame(run, run.pending)
        try:
            run.recorder.close(flush_timeout_s=STREAM_FLUSH_TIMEOUT_S if self.sink.url else None)
        finally:
            run.rec.disconnect()  # finalises the .rrd (footer) and closes any viewer stream
        r = run.recorder
        log.info("run %s: closed %s (%d frames, %d decisions, steps %s..%s)", run_id, run.path, r.frames,
                 r.decisions, r.first_step, r.last_step)
        self.closed.append(run.path)
        self._closed_ids.add(run_id)

    def expire(self) -> None:
        """Close the recordings of runs that finished more than `linger_s` ago; drop stale early messages."""
        now = self._clock()
        for run_id in [r for r, (first_s, _) in self._early.items() if now - first_s >= EARLY_KEEP_S]:
            self._drop_early(run_id)
        for run_id, run in list(self._runs.items()):
            if run.finished_at is not None and now - run.finished_at >= self.linger_s:
                self._close(run_id)

    def close_all(self) -> None:
        """Close every open recording (shutdown)."""
        for run_id in list(self._runs):
            try:
                self._close(run_id)
            except Exception:
                log.exception("run %s: closing its recording failed", run_id)

    @property
    def open_runs(self) -> list[str]:
        return list(self._runs)


def spawn_viewer(port: int) -> None:
    """Start a detached Rerun viewer listening on `port` (a no-op when one already listens there)."""
    import rerun as rr

    from .content import APPLICATION_ID

    # The viewer binary ships with rerun-sdk next to this interpreter; the venv's bin may not be on PATH.
    local = Path(sys.executable).with_name("rerun")
    rr.spawn(port=port, connect=False, executable_path=str(local) if local.is_file() else None,
             recording=rr.RecordingStream(APPLICATION_ID))


def lower_priority(niceness: int) -> None:
    """Give this process's CPU share to the simulation when the machine is busy.

    With Linux's autogroup scheduling (each session is a group, and the launcher starts every service in
    its own session) a thread's nice value only matters inside its group, so when this process leads its
    own session the group's nice is raised too (/proc/self/autogroup); os.nice covers the logging thread
    and the threads rerun starts later.
    """
    try:
        os.nice(niceness)
    except OSError as exc:
        log.debug("nice(%d) refused: %s", niceness, exc)
    if os.getsid(0) != os.getpid():
        return  # not our own session: its autogroup is shared (e.g. the user's terminal), leave it alone
    try:
        Path("/proc/self/autogroup").write_text(f"{niceness}\n")
    except OSError as exc:  # no autogroup (other kernels, containers that hide it): os.nice is what there is
        log.debug("autogroup nice not set: %s", exc)


def restore_priority() -> None:
    """Back to normal priority for shutdown, when permitted (root or CAP_SYS_NICE; otherwise a no-op).

    Shutdown is off the simulation's path (the launcher stops the bridge after the runs), and a starved
    bridge on a busy machine could otherwise outlive the launcher's grace period and lose its last data.
    """
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
        if os.getsid(0) == os.getpid():
            Path("/proc/self/autogroup").write_text("0\n")
    except OSError:
        pass


def warm_up() -> None:
    """Import rerun and build a layout once before announcing readiness.

    The first recording otherwise pays ~1.5 s of CPU (imports, blueprint types) right when a run starts,
    competing with the simulation's processes for the machine's cores.
    """
    from mindcavs_proto import load_scenario

    from .content import blueprint

    blueprint(load_scenario("S1"))


def authentic_record(identity: Identity, message: SignedAuditRecord | AuditRecord) -> AuditRecord | None:
    """The record to show, or None when a trust bundle is set and its MEC did not sign this content.

    As cloud-audit judges it: an envelope of a MEC speaking for the record's own mec_id, over the record's
    hash, and content that hashes to that hash; refusals are counted and logged (once per signer) by the
    verifier. A live view is no evidence, but a forged decision must not appear in it either.
    """
    signed = isinstance(message, SignedAuditRecord)
    record = message.record if signed else message
    if identity.verifier is None:
        return record
    envelope = message.envelope if signed else None
    verdict = identity.verifier.verify("audit-record", record_digest(record.hash), envelope, record.mec_id)
    if not verdict:
        return None
    if compute_hash(record) != record.hash:
        assert envelope is not None  # verify() refuses an unsigned record
        identity.verifier.fail(Reason.BAD_CONTENT, envelope.signer, "audit-record", "content does not hash to its hash")
        return None
    return record


def _put_if_authentic(events: queue.SimpleQueue[Any], identity: Identity, message: Any) -> None:
    record = authentic_record(identity, message)
    if record is not None:
        events.put(record)


def run_bridge(settings: BridgeSettings) -> int:
    """Subscribe, announce readiness, record until SIGTERM / SIGINT, close every recording; returns the exit code."""
    out_dir, sink, niceness = settings.out_dir, settings.sink(), settings.niceness
    try:  # the bridge signs nothing; with a trust bundle it records only what the right participant signed
        identity = load_identity("", "", settings.trust_bundle)
    except SecurityError as exc:
        sys.stderr.write(f"rerun-bridge: bad setting BRIDGE_TRUST_BUNDLE: {exc}\n")
        return 2
    warm_up()
    events: queue.SimpleQueue[Any] = queue.SimpleQueue()

    def _stop(*_: object) -> None:
        events.put(_STOP)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _stop)
    keys = Keys(settings.region)
    bridge = Bridge(out_dir, sink, linger_s=settings.linger_s)
    if sink.mode == "spawn":
        assert sink.url is not None
        try:
            spawn_viewer(int(sink.url.rsplit(":", 1)[1].split("/", 1)[0]))
        except Exception as exc:  # no display, no viewer binary: the recording files are still written
            log.warning("could not spawn a Rerun viewer (%s); recordings are still saved", exc)
    try:
        session = bus.open_session(settings)
    except Exception as exc:  # zenoh raises ZError when the router is unreachable
        sys.stderr.write(f"rerun-bridge: cannot reach the Zenoh router at {settings.zenoh_connect}: {exc}\n")
        return 1
    with session:
        on_message = lambda message, _key: events.put(message)  # noqa: E731 - zenoh thread: enqueue only
        subscribers = [
            bus.subscribe(session, keys.manifest_all(), RunManifest, on_message, identity=identity, kind="manifest"),
            bus.subscribe(session, keys.tick(), Tick, on_message, identity=identity, kind="tick"),
            bus.subscribe(session, keys.control_all(), Control, on_message, identity=identity, kind="control",
                          subject_of_key=last_chunk),
            bus.subscribe(session, keys.intent_all(), IntentRequest, on_message, identity=identity, kind="intent",
                          subject_of_key=last_chunk),
            # Arbiters with a key publish each record in its envelope; the recording shows the record.
            bus.subscribe(session, keys.audit_all(), SignedAuditRecord | AuditRecord,
                          lambda m, _key: _put_if_authentic(events, identity, m)),
            bus.subscribe(session, keys.run_result_all(), RunResult, on_message, identity=identity,
                          kind="run-result"),
        ]
        token = bus.declare_liveliness(session, keys.alive(SERVICE_NAME, "main")) if SERVICE_NAME in SERVICES else None
        log.info("%s (router %s, region %s, out %s, rerun %s)", READY_LINE, settings.zenoh_connect, settings.region,
                 out_dir, sink.mode if sink.url is None else f"{sink.mode} {sink.url}")
        if niceness:
            lower_priority(niceness)  # only now, so start-up (which the launcher waits for) is not starved
        try:
            while True:
                try:
                    message = events.get(timeout=0.5)
                except queue.Empty:
                    bridge.expire()
                    continue
                if message is _STOP:
                    break
                _handle(bridge, message)
                bridge.expire()
            restore_priority()
            drain_until = time.monotonic() + STOP_DRAIN_MAX_S
            while bridge.open_runs and (left_s := drain_until - time.monotonic()) > 0:
                try:
                    message = events.get(timeout=min(STOP_DRAIN_IDLE_S, left_s))
                except queue.Empty:
                    break
                if message is not _STOP:
                    _handle(bridge, message)
        finally:
            if token is not None:
                token.undeclare()
            for sub in subscribers:
                sub.undeclare()
            bridge.close_all()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    log.info("rerun-bridge stopped (cpu %.2f s user + %.2f s system, max rss %.0f MiB)", usage.ru_utime,
             usage.ru_stime, usage.ru_maxrss / 1024)
    return 0


def _handle(bridge: Bridge, message: Any) -> None:
    try:
        bridge.handle(message)
    except Exception:  # one bad message must not end the recording of everything else
        log.exception("failed to record %s", type(message).__name__)


def _env_help() -> str:
    lines = ["settings (environment variables):"]
    for name, info in BridgeSettings.model_fields.items():
        lines.append(f"  BRIDGE_{name.upper():<24} {info.description or ''} (default: {info.default!r})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point: read BRIDGE_* settings, record until SIGTERM / SIGINT, return the exit status."""
    parser = argparse.ArgumentParser(prog=SERVICE_NAME, description=__doc__, epilog=_env_help(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(argv)
    settings = load_settings(BridgeSettings, SERVICE_NAME)
    logging.basicConfig(level=settings.log_level, stream=sys.stdout,
                        format="%(asctime)s rerun-bridge %(levelname)s %(message)s")
    return run_bridge(settings)
