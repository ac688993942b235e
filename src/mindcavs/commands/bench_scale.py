"""`mindcavs bench scale`: how the whole stack scales with the fleet, on generated traffic, through `mindcavs run`.

For each fleet size and mode it generates an all-connected 4-lane scenario (`mindcavs scenario generate`'s
generator, seed given), runs it with `mindcavs run` as a child process (security on, the launcher's default
vehicles per process), and samples every process of that launch from /proc while it runs: resident memory (sum of
VmRSS, and of Pss, each shared page split among the processes mapping it) and CPU seconds. It reports the
real-time factor (sim seconds per wall second of the conductor's loop), memory total and per vehicle, CPU ms per
vehicle-step, the bytes of one tick and the arbiter's decisions per second of that run, and per MEC region (one
by default, `--regions N` splits the road) its decisions, decisions per second and arbitration time p99, read from
the run's audit records.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from ._bench import attach, machine, python_reference_ms

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))
SAMPLE_S = 0.5
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
LANES = 4


@dataclass
class Sample:
    """The launch's processes at one moment: memory summed over them (MB), CPU seconds of each pid, and whether
    the conductor (the run itself) had started."""

    rss_mb: float
    pss_mb: float
    cpu_s: dict[int, float]
    running: bool = False
    rss_mb_by_service: dict[str, float] = field(default_factory=dict)  # VmRSS summed per service (SERVICE_MARKS)
    service_by_pid: dict[int, str] = field(default_factory=dict)


def proc_kib(path: str, field: str) -> int:
    """A `Field:  N kB` line of a /proc file, in KiB (0 when the process is gone)."""
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(field):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of `pid` so far (None when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime, stime


def descendants(pid: int) -> list[int]:
    """`pid`'s children, their children, ... (Linux /proc/<pid>/task/*/children)."""
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for task in tasks:
            try:
                with open(f"/proc/{parent}/task/{task}/children") as fh:
                    kids = [int(k) for k in fh.read().split()]
            except OSError:
                continue
            found += kids
            todo += kids
    return found


# What a launch's process is, by a word of its command line (first match wins); others count as "other".
SERVICE_MARKS = (
    ("sim-conductor", (b"sim_conductor", b"sim-conductor")),
    ("vehicle-agent", (b"vehicle_agent", b"vehicle-agent")),
    ("mec-arbiter", (b"mec_arbiter", b"mec-arbiter")),
    ("cloud-audit", (b"cloud_audit", b"cloud-audit")),
    ("rerun-bridge", (b"rerun_bridge", b"rerun-bridge")),
    ("zenoh-router", (b"mindcavs.router", b"zenohd")),
)


def service_of(cmdline: bytes) -> str:
    """The service a process runs, from its command line (see SERVICE_MARKS)."""
    for name, marks in SERVICE_MARKS:
        if any(mark in cmdline for mark in marks):
            return name
    return "other"


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read()
    except OSError:
        return b""


def sample(pids: list[int]) -> Sample:
    cpu = {pid: c for pid in pids if (c := proc_cpu_s(pid)) is not None}
    by_service: dict[str, float] = {}
    service_by_pid: dict[int, str] = {}
    running = False
    for p in pids:
        service = service_by_pid[p] = service_of(_cmdline(p))
        running = running or service == "sim-conductor"
        by_service[service] = by_service.get(service, 0.0) + proc_kib(f"/proc/{p}/status", "VmRSS:") / 1024.0
    pss = sum(proc_kib(f"/proc/{p}/smaps_rollup", "Pss:") for p in pids) / 1024.0
    return Sample(sum(by_service.values()), pss, cpu, running=running, rss_mb_by_service=by_service,
                  service_by_pid=service_by_pid)


def run_cpu_s_by_pid(samples: list[Sample]) -> dict[int, float]:
    """CPU seconds of each process from the conductor's start to the last sample (start-up of the services
    before it excluded; the conductor's own start-up included): what the run costs, not the launch."""
    first = next((i for i, s in enumerate(samples) if s.running), None)
    if first is None:
        return {}
    baseline = samples[first - 1].cpu_s if first > 0 else {}
    last: dict[int, float] = {}
    for s in samples[first:]:  # a process's latest sample is its total so far (an exited one keeps its last)
        last.update(s.cpu_s)
    return {pid: total - baseline.get(pid, 0.0) for pid, total in last.items()}


def run_cpu_s(samples: list[Sample]) -> float:
    """CPU seconds of every process of the run (run_cpu_s_by_pid, summed)."""
    return sum(run_cpu_s_by_pid(samples).values())


def run_cpu_s_by_service(samples: list[Sample]) -> dict[str, float]:
    """run_cpu_s_by_pid summed per service."""
    service: dict[int, str] = {}
    for s in samples:  # a process that has exited has no command line left: keep what it was seen running
        service.update({pid: name for pid, name in s.service_by_pid.items() if name != "other" or pid not in service})
    totals: dict[str, float] = {}
    for pid, cpu in run_cpu_s_by_pid(samples).items():
        name = service.get(pid, "other")
        totals[name] = totals.get(name, 0.0) + cpu
    return {name: round(totals[name], 2) for name in sorted(totals)}


def summarize(vehicles: int, run: dict[str, Any], dt_s: float, samples: list[Sample], tick_bytes: int) -> dict:
    """The figures of one fleet and mode from its results.json entry and its /proc samples (pure)."""
    steps = int(run["steps"])
    wall_s = float(run["wall_time_s"])
    cpu_s = run_cpu_s(samples)
    rss = max((s.rss_mb for s in samples), default=0.0)
    pss = max((s.pss_mb for s in samples), default=0.0)
    decisions = sum(run.get("decisions", {}).values())
    return {
        "vehicles": vehicles,
        "mode": run["mode"],
        "steps": steps,
        "sim_s": round(steps * dt_s, 3),
        "wall_s": round(wall_s, 3),
        "realtime_factor": round(steps * dt_s / wall_s, 3) if wall_s > 0 else None,
        "rss_mb_total": round(rss, 1),
        "rss_mb_per_vehicle": round(rss / vehicles, 2),
        "pss_mb_total": round(pss, 1),
        "pss_mb_per_vehicle": round(pss / vehicles, 2),
        # each service's own peak (they need not peak together): which process the memory is in
        "rss_mb_peak_by_service": {
            name: round(max(s.rss_mb_by_service.get(name, 0.0) for s in samples), 1)
            for name in sorted({n for s in samples for n in s.rss_mb_by_service})
        },
        "cpu_ms_per_vehicle_step": round(1000.0 * cpu_s / (vehicles * steps), 3) if steps else None,
        "cpu_s_by_service": run_cpu_s_by_service(samples),  # where that CPU went
        "tick_bytes": tick_bytes,
        "arbiter_decisions": decisions,
        "arbiter_decisions_per_s": round(decisions / wall_s, 1) if wall_s > 0 else None,
        "completed": run["completed"],
        "goal_reach_rate": run.get("goal_reach_rate"),
        "crashed_vehicles": run.get("crashed_vehicles"),
    }


def tick_bytes(spec: Any) -> int:
    """Bytes of the step-0 tick of `spec` without its run info: one BSM per vehicle (what every agent receives)."""
    from mindcavs_proto import BSM, Tick

    width_m = spec.road.lane_width_m
    bsms = tuple(BSM(vehicle_id=v.vehicle_id, step=0, sim_time_s=0.0, x_m=v.x_m, y_m=(v.lane - 1) * width_m,
                     speed_mps=v.speed_mps, heading_rad=0.0, lane=v.lane) for v in spec.vehicles)
    return len(Tick(run_id=f"{spec.name}-x-s0", step=0, sim_time_s=0.0, bsms=bsms).model_dump_json().encode())


def per_region(audit_db: Path, wall_s: float) -> dict[str, dict[str, float | int | None]]:
    """Each MEC's decisions (requests answered, not the yielders' records), decisions per wall second and
    arbitration time p99 (ms, the core's own, as its audit records say)."""
    if not audit_db.is_file():
        return {}
    with sqlite3.connect(audit_db) as db:
        rows = db.execute("SELECT mec_id, json_extract(body, '$.arbitration_latency_ms') FROM audit_records "
                          "WHERE json_extract(body, '$.caused_by') IS NULL").fetchall()
    by_mec: dict[str, list[float]] = {}
    for mec_id, latency_ms in rows:
        by_mec.setdefault(mec_id, []).append(float(latency_ms))
    out: dict[str, dict[str, float | int | None]] = {}
    for mec_id, latencies in sorted(by_mec.items()):
        latencies.sort()
        p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))]
        out[mec_id] = {"decisions": len(latencies),
                       "decisions_per_s": round(len(latencies) / wall_s, 1) if wall_s > 0 else None,
                       "arbitration_p99_ms": round(p99, 3)}
    return out


def measure(vehicles: int, mode: str, seed: int, sim_s: float, workdir: Path, regions: int = 1) -> dict[str, Any]:
    """One `mindcavs run` of the generated fleet in `mode`, sampled from /proc; its summary."""
    from mindcavs.traffic import TrafficParams, generate, to_toml

    spec = generate(TrafficParams(vehicles=vehicles, seed=seed, timeout_s=sim_s, regions=regions))
    scenario = workdir / f"{spec.name}.toml"
    scenario.write_text(to_toml(spec, f"mindcavs bench scale (vehicles {vehicles}, seed {seed})"), encoding="utf-8")
    out = workdir / f"{spec.name}-{mode}"
    argv = [MINDCAVS, "run", "--scenario", str(scenario), "--mode", mode, "--runs", "1", "--seed", "0",
            "--rerun", "off", "--out", str(out)]
    env = {**os.environ, "COLUMNS": "400", "NO_COLOR": "1"}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    printed: list[str] = []
    reader = threading.Thread(target=lambda: printed.extend(proc.stdout), daemon=True)
    reader.start()
    samples: list[Sample] = []
    while proc.poll() is None:
        pids = descendants(proc.pid)
        if pids:
            samples.append(sample(pids))
        time.sleep(SAMPLE_S)
    reader.join(timeout=10)
    if proc.returncode != 0:
        tail = "".join(printed)[-2000:]
        raise RuntimeError(f"mindcavs run of {vehicles} vehicles ({mode}) exited {proc.returncode}:\n{tail}")
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    agents = len({m for line in printed for m in re.findall(r"vehicle-agents?-[\w+]+=\d+", line)})
    return {**summarize(vehicles, run, spec.dt_s, samples, tick_bytes(spec)), "agent_processes": agents or None,
            "regions": regions, "per_region": per_region(out / "audit.sqlite", float(run["wall_time_s"]))}


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"--vehicles: expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise typer.BadParameter(f"--vehicles: every fleet size must be at least 1, got {text!r}")
    return values


def scale(
    vehicles: Annotated[str, typer.Option(help="fleet sizes, comma-separated")] = "25,50,100,200",
    modes: Annotated[str, typer.Option(help="modes, comma-separated (ia, fcfs, marl, mind)")] = "ia,mind",
    seed: Annotated[int, typer.Option(min=0, help="seed of the generated traffic")] = 0,
    sim_s: Annotated[float, typer.Option(min=1.0, help="simulated seconds per run (the scenario's timeout)")] = 30.0,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    plot: Annotated[Path | None, typer.Option(help="also draw the figures against fleet size as a PNG",
                                              dir_okay=False)] = None,
    keep: Annotated[Path | None, typer.Option(help="keep the generated scenarios and runs here")] = None,
    regions: Annotated[int, typer.Option(min=1, max=16, help="MEC regions the road is split into (one arbiter "
                                         "each)")] = 1,
) -> None:
    """Real-time factor, memory, CPU per vehicle-step, tick bytes and arbiter decisions/s against fleet size."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..cli import MODES

    fleets = _ints(vehicles)
    wanted = [m.strip() for m in modes.split(",") if m.strip()]
    bad = [m for m in wanted if m not in MODES]
    if bad or not wanted:
        raise typer.BadParameter(f"--modes: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(MODES)}")
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        workdir = keep or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task("scale", total=len(fleets) * len(wanted))
            for n in fleets:
                for mode in wanted:
                    bar.update(task, description=f"{n} vehicles · {mode}")
                    # this machine's speed moves within minutes: say how fast it was around each run
                    before_ms = python_reference_ms()
                    try:
                        result = measure(n, mode, seed, sim_s, workdir, regions)
                    except RuntimeError as exc:
                        result = {"vehicles": n, "mode": mode, "error": str(exc)[-500:]}
                    result["python_reference_ms_before_after"] = [before_ms, python_reference_ms()]
                    results.append(result)
                    bar.advance(task)
    report = {"runs": results, "regions": regions, "seed": seed, "sim_s": sim_s, "machine": machine()}
    if plot is not None:
        _plot(plot, results, report["machine"])
    typer.echo(json.dumps(report) if json_out else json.dumps(report, indent=2))


def _plot(path: Path, results: list[dict[str, Any]], machine_info: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("realtime_factor", "real-time factor (sim s / wall s)"), ("rss_mb_total", "RSS total (MB)"),
              ("cpu_ms_per_vehicle_step", "CPU ms per vehicle-step"), ("tick_bytes", "tick bytes"))
    fig, axes = plt.subplots(1, len(panels), figsize=(16, 3.8))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for mode in sorted({r["mode"] for r in results}):
            rows = sorted((r for r in results if r["mode"] == mode and r.get(key) is not None),
                          key=lambda r: r["vehicles"])
            ax.plot([r["vehicles"] for r in rows], [r[key] for r in rows], marker="o", label=mode)
        if key == "realtime_factor":
            ax.axhline(1.0, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("vehicles")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.suptitle(f"mindcavs bench scale · {machine_info['cpus']} CPUs, load {machine_info['loadavg_1m']}, "
                 f"python reference {machine_info['python_reference_ms']} ms", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def register(app: typer.Typer) -> None:
    """Add `mindcavs bench scale`."""
    attach(app).command("scale")(scale)
