"""Benchmark of the recording cost; prints JSON (`python -m mindcavs.rerun_bench`).

Two measurements:

1. `synthetic`: a synthetic run of N ticks (default 600 = 60 s of sim time) published over a real Zenoh
   router to a real bridge process; reports the bridge's CPU time (user + system, from /proc) spent on
   that run, the publishing wall time and the recording's size. Also the in-process cost of the shared
   content logger for the same messages (no Zenoh).
2. `stack` (with `--stack-runs K`): whole `mindcavs run`-equivalent stacks (the launcher's own
   plan_launch / run_stack) of a scenario, K times without and K times with a bridge process added to
   the plan, alternating; reports wall time from spawn to teardown and the conductor's run-loop wall time
   (results.json `wall_time_s`), and whether telemetry.jsonl was byte-identical. This composes the
   launcher with the bridge process the way the launcher's `--rerun save` is meant to.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mindcavs_proto import AuditRecord, Control, IntentRequest, Keys, Tick, bus, load_scenario
from mindcavs_proto.settings import ZenohSettings
from rerun_bridge.node import READY_LINE, RECORDING_FILE, Bridge
from rerun_bridge.sink import SinkSpec
from rerun_bridge.synthetic import synthetic_run

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _children_cpu_s() -> float:
    """User + system CPU seconds of every child process waited for so far (the stack's processes)."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _bridge_cpu_from_log(path: Path) -> float:
    """The CPU time the bridge reports in its last log line ("stopped (cpu U s user + S s system ...")."""
    import re

    match = re.search(r"cpu ([0-9.]+) s user \+ ([0-9.]+) s system", path.read_text(errors="replace"))
    return float(match.group(1)) + float(match.group(2)) if match else float("nan")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _key(keys: Keys, message: Any) -> str:
    if isinstance(message, Tick):
        return keys.tick()
    if isinstance(message, Control):
        return keys.control(message.vehicle_id)
    if isinstance(message, IntentRequest):
        return keys.intent(message.vehicle_id)
    if isinstance(message, AuditRecord):
        return keys.audit(message.mec_id)
    raise TypeError(type(message))


def bench_in_process(steps: int) -> dict[str, Any]:
    """CPU time of the shared content logger alone for a synthetic run of `steps` ticks."""
    from rerun_bridge.node import warm_up

    run = synthetic_run(steps)
    messages = run.in_order()
    warm_up()  # imports and first layout are start-up cost, measured apart from the run
    with tempfile.TemporaryDirectory() as tmp:
        bridge = Bridge(Path(tmp), SinkSpec("save"), linger_s=0)
        t0, w0 = time.process_time(), time.perf_counter()
        for m in messages:
            bridge.handle(m)
        cpu, wall = time.process_time() - t0, time.perf_counter() - w0
        size = bridge.closed[0].stat().st_size
    return {"ticks": len(run.ticks), "messages": len(messages), "cpu_s": round(cpu, 3), "wall_s": round(wall, 3),
            "cpu_ms_per_tick": round(1000 * cpu / len(run.ticks), 3), "recording_bytes": size}


def bench_bridge_process(steps: int, tick_interval_s: float) -> dict[str, Any]:
    """A real bridge process on a real router, fed a synthetic run; its CPU time for the run."""
    run = synthetic_run(steps)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    region = "bench"
    keys = Keys(region)
    out = Path(tempfile.mkdtemp(prefix="rerun-bench-"))
    router = bus.open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=endpoint))
    bridge_env = {"BRIDGE_ZENOH_CONNECT": endpoint, "BRIDGE_REGION": region, "BRIDGE_OUT_DIR": str(out),
                  "BRIDGE_RERUN": "save", "BRIDGE_LINGER_S": "0"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rerun_bridge"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1", **bridge_env},
    )
    try:
        assert proc.stdout is not None
        for raw in proc.stdout:
            if READY_LINE.encode() in raw:
                break
        else:
            raise RuntimeError("bridge exited before it was ready")
        with bus.open_session(ZenohSettings(zenoh_connect=endpoint, region=region)) as session:
            pubs = {k: session.declare_publisher(k) for k in {_key(keys, m) for m in run.in_order()}}
            while not all(p.matching_status.matching for p in pubs.values()):
                time.sleep(0.05)
            cpu0 = _cpu_s(proc.pid)
            w0 = time.perf_counter()
            for m in run.in_order():
                pubs[_key(keys, m)].put(m.model_dump_json())
                if isinstance(m, Tick) and tick_interval_s > 0:
                    time.sleep(tick_interval_s)
            publish_wall = time.perf_counter() - w0
            for raw in proc.stdout:  # the final tick closes the recording (linger 0)
                if b": closed " in raw:
                    break
            cpu = _cpu_s(proc.pid) - cpu0
            for p in pubs.values():
                p.undeclare()
        size = (out / run.run_id / RECORDING_FILE).stat().st_size
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        router.close()
        shutil.rmtree(out, ignore_errors=True)
    return {"ticks": len(run.ticks), "tick_interval_s": tick_interval_s, "bridge_cpu_s": round(cpu, 3),
            "bridge_cpu_ms_per_tick": round(1000 * cpu / len(run.ticks), 3),
            "publish_wall_s": round(publish_wall, 3), "recording_bytes": size}


def bench_stack(scenario_ref: str, mode: str, runs: int, keep_dir: Path | None = None) -> dict[str, Any]:
    """Whole stacks without and with a bridge process, alternating; wall times and telemetry identity."""
    from rich.console import Console

    from mindcavs.launcher import Experiment, plan_launch, run_stack

    spec = load_scenario(scenario_ref)
    experiments = [Experiment(scenario_ref, spec, mode, 1, 0)]
    samples: dict[str, list[dict[str, float]]] = {"off": [], "save": []}
    telemetry: dict[str, set[bytes]] = {"off": set(), "save": set()}
    decisions: list[int] = []
    root = keep_dir or Path(tempfile.mkdtemp(prefix="rerun-bench-stack-"))
    try:
        for i in range(runs):
            for variant in ("off", "save"):
                out = root / f"{variant}-{i}"
                plan = plan_launch(experiments, out, rerun=variant)
                t0, cpu0 = time.perf_counter(), _children_cpu_s()
                results = run_stack(plan, experiments, out, Console(file=io.StringIO()))
                wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
                (entry,) = results["runs"]
                sample = {"wall_s": wall, "run_loop_s": entry["wall_time_s"], "stack_cpu_s": cpu}
                if variant == "save":
                    sample["bridge_cpu_s"] = _bridge_cpu_from_log(out / "logs" / "rerun-bridge.log")
                samples[variant].append(sample)
                telemetry[variant].add((out / entry["run_id"] / "telemetry.jsonl").read_bytes())
                if variant == "save":
                    from rerun_bridge.readback import summarize

                    summary = summarize(out / entry["run_id"] / RECORDING_FILE)
                    decisions.append(len(summary.decisions) - sum(entry["decisions"].values()))
    finally:
        if keep_dir is None:
            shutil.rmtree(root, ignore_errors=True)

    def stats(values: list[float]) -> dict[str, float]:
        return {"mean": round(statistics.mean(values), 3),
                "std": round(statistics.stdev(values), 3) if len(values) > 1 else 0.0,
                "min": round(min(values), 3), "max": round(max(values), 3)}

    return {
        "scenario": scenario_ref, "mode": mode, "runs_each": runs,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "without_bridge": {k: stats([s[k] for s in samples["off"]]) for k in ("wall_s", "run_loop_s", "stack_cpu_s")},
        "with_bridge": {k: stats([s[k] for s in samples["save"]])
                        for k in ("wall_s", "run_loop_s", "stack_cpu_s", "bridge_cpu_s")},
        "telemetry_identical": len(telemetry["off"] | telemetry["save"]) == 1,
        "recording_decisions_minus_arbiter_count": decisions,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mindcavs.rerun_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=600, help="ticks of the synthetic run")
    parser.add_argument("--tick-interval-s", type=float, default=0.0,
                        help="wall pause after each published tick (0: as fast as possible)")
    parser.add_argument("--stack-runs", type=int, default=0, help="also run whole stacks K times each way")
    parser.add_argument("--scenario", default="S1")
    parser.add_argument("--mode", default="mind")
    parser.add_argument("--keep-dir", type=Path, help="keep the stacks' output folders (logs) here")
    parser.add_argument("--skip-synthetic", action="store_true", help="only the stack measurement")
    args = parser.parse_args(argv)
    report: dict[str, Any] = {}
    if not args.skip_synthetic:
        report["in_process"] = bench_in_process(args.steps)
        report["bridge_process"] = bench_bridge_process(args.steps, args.tick_interval_s)
    if args.stack_runs:
        report["stack"] = bench_stack(args.scenario, args.mode, args.stack_runs, args.keep_dir)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
