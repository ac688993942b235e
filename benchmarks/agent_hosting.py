"""Memory and time of the vehicle agents with one vs several vehicles per process, through `mindcavs run`.

    .venv/bin/python benchmarks/agent_hosting.py SCENARIO.toml --mode ia --per-process 1,12 [--out /tmp/hosting]

For each value of --per-process it runs `mindcavs run --scenario SCENARIO --mode MODE --runs 1 --seed 0 --rerun off
--vehicles-per-process N` as a child process, reads the process list the launcher prints, and samples every agent
process (`vehicle-agent-*`, `vehicle-agents-*`) from /proc every 0.25 s while the run goes on: the sum of VmRSS
(resident memory, shared library pages counted in every process, as `ps` shows it) and of Pss (each shared page
split among the processes that map it: what the agents really add to the machine), and their CPU seconds (user +
system) at the last sample. It prints one JSON line per value with those figures and the conductor's
`wall_time_s` from results.json. Composes the stack through the `mindcavs` command only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from mindcavs.commands.bench_scale import proc_cpu_s, proc_kib

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))
SAMPLE_S = 0.25


def measure(scenario: str, mode: str, per_process: int, out: Path) -> dict:
    env = {**os.environ, "COLUMNS": "400", "NO_COLOR": "1"}
    argv = [MINDCAVS, "run", "--scenario", scenario, "--mode", mode, "--runs", "1", "--seed", "0", "--rerun", "off",
            "--out", str(out), "--vehicles-per-process", str(per_process)]
    started = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    printed: list[str] = []
    reader = threading.Thread(target=lambda: printed.extend(proc.stdout), daemon=True)
    reader.start()
    agents: dict[str, int] = {}
    peak_rss_kib = peak_pss_kib = 0
    cpu: dict[int, float] = {}
    while proc.poll() is None:
        text = "".join(printed)
        if not agents and "All services alive" in text:
            listing = text.split("processes:", 1)[1].split("All services alive", 1)[0]
            agents = {n: int(p) for n, p in re.findall(r"([\w-]+)=(\d+)", listing) if n.startswith("vehicle-agent")}
        if agents:
            rss = sum(proc_kib(f"/proc/{pid}/status", "VmRSS:") for pid in agents.values())
            pss = sum(proc_kib(f"/proc/{pid}/smaps_rollup", "Pss:") for pid in agents.values())
            peak_rss_kib, peak_pss_kib = max(peak_rss_kib, rss), max(peak_pss_kib, pss)
            for pid in agents.values():
                if (seconds := proc_cpu_s(pid)) is not None:
                    cpu[pid] = seconds
        time.sleep(SAMPLE_S)
    reader.join(timeout=5)
    elapsed_s = time.monotonic() - started
    if proc.returncode != 0:
        raise SystemExit(f"mindcavs run failed ({proc.returncode}):\n{''.join(printed)[-3000:]}")
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    return {
        "scenario": Path(scenario).stem, "mode": mode, "vehicles_per_process": per_process,
        "agent_processes": len(agents), "agent_rss_mb": round(peak_rss_kib / 1024, 1),
        "agent_pss_mb": round(peak_pss_kib / 1024, 1), "agent_cpu_s": round(sum(cpu.values()), 1),
        "conductor_wall_time_s": run["wall_time_s"], "steps": run.get("steps"),
        "launcher_elapsed_s": round(elapsed_s, 1),
        "completed": run["completed"], "failed_agents": run["failed_agents"],
        "load_average": os.getloadavg()[0],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("--mode", default="ia")
    parser.add_argument("--per-process", default="1,12", help="comma-separated vehicles-per-process values")
    parser.add_argument("--out", type=Path, default=Path("/tmp/agent-hosting"))
    args = parser.parse_args()
    for value in (int(v) for v in args.per_process.split(",")):
        out = args.out / f"per{value}"
        print(json.dumps(measure(args.scenario, args.mode, value, out)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
