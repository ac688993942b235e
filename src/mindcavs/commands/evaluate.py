"""`mindcavs evaluate`: S1-S3 x every mode x N seeds through the real services, then table, figures, report."""

from __future__ import annotations

import json
import sqlite3
import time
from collections import defaultdict
from pathlib import Path
from typing import Annotated

import typer
from mindcavs_proto import load_scenario
from rich.console import Console

console = Console()
ALL_MODES = ("ia", "fcfs", "marl", "mind")


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)


def evaluate(
    runs: Annotated[int, typer.Option(min=1, help="runs (seeds) per scenario and mode")] = 10,
    out: Annotated[Path, typer.Option(help="output folder; runs already in it are kept, not redone")] = Path(
        "runs/evaluation"
    ),
    seed: Annotated[int, typer.Option(min=0, help="seed of the first run")] = 0,
    scenarios: Annotated[str, typer.Option(help="comma-separated scenarios")] = "S1,S2,S3",
    modes: Annotated[str | None, typer.Option(help="comma-separated modes (default: every built mode)")] = None,
    rerun: Annotated[str, typer.Option(help="Rerun recording per run: save | off")] = "off",
) -> None:
    """Run every scenario x mode x seed on one local stack (resumable) and write the paper's Table I and figures."""
    from ..evaluation.report import load_results, write_figures, write_report, write_tables
    from ..launcher import BUILT_MODES, Experiment, LaunchError, install_sigterm_as_interrupt, plan_launch, run_stack

    wanted_modes = [m.strip() for m in modes.split(",") if m.strip()] if modes else list(BUILT_MODES)
    unknown = [m for m in wanted_modes if m not in ALL_MODES]
    if unknown:
        console.print(f"[red]error:[/] unknown mode(s) {', '.join(unknown)}; choose from {', '.join(ALL_MODES)}")
        raise typer.Exit(2)
    missing = [m for m in wanted_modes if m not in BUILT_MODES]
    if missing:
        console.print(f"[red]error:[/] mode(s) {', '.join(missing)} not built yet (built: {', '.join(BUILT_MODES)})")
        raise typer.Exit(2)
    experiments = []
    for name in (s.strip() for s in scenarios.split(",") if s.strip()):
        spec = load_scenario(name)
        experiments += [Experiment(name, spec, mode, runs, seed) for mode in wanted_modes]
    install_sigterm_as_interrupt()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    try:
        run_stack(plan_launch(experiments, out, resume=True, rerun=rerun), experiments, out, console)
    except LaunchError as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        console.print("[yellow]interrupted; finished runs are kept and a re-run resumes from them[/]")
        raise typer.Exit(130) from None
    results = load_results(out / "results.json")
    wanted = {rid for e in experiments for rid in e.run_ids}
    results["runs"] = [r for r in results["runs"] if r["run_id"] in wanted]
    # A composition tool may use a service's pure core: the same summary the conductor writes.
    from sim_conductor.domain.metrics import summarize

    results["summary"] = summarize(results["runs"])
    (out / "evaluation.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    md, csv_path = write_tables(results["summary"], out)
    figures = write_figures(results["runs"], out)
    report = write_report(results, out, rationales=_example_rationales(out / "audit.sqlite"),
                          decision_delays_s=_decision_delays_s(out / "audit.sqlite"))
    console.print(f"{len(results['runs'])} runs in {time.perf_counter() - started:.0f} s. Wrote {md}, {csv_path}, "
                  f"{report} and {', '.join(str(f) for f in figures)}")


def _example_rationales(db_path: Path, per_kind: int = 3) -> dict[str, list[str]]:
    """A few distinct decision rationales per kind, each with the run it is from (empty if unreadable)."""
    if not db_path.is_file():
        return {}
    found: dict[str, list[str]] = defaultdict(list)
    seen: set[str] = set()
    try:
        with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True) as conn:
            for kind, body in conn.execute("SELECT kind, body FROM audit_records ORDER BY seq"):
                record = json.loads(body)
                text = record.get("rationale", "")
                if len(found[kind]) < per_kind and text not in seen:
                    seen.add(text)
                    found[kind].append(f"{text} ({record.get('run_id')}, {record.get('vehicle_id')})")
    except (sqlite3.Error, json.JSONDecodeError):
        return {}
    return dict(found)


def _decision_delays_s(db_path: Path, dt_s: float = 0.1) -> dict[str, dict[str, float]]:
    """Per scenario and mode: mean and max time from a request's step to its decision taking effect."""
    if not db_path.is_file():
        return {}
    delays: dict[str, list[float]] = defaultdict(list)
    try:
        with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True) as conn:
            for body, in conn.execute("SELECT body FROM audit_records"):
                record = json.loads(body)
                scenario, mode = str(record.get("run_id", "")).split("-")[:2]
                delays[f"{scenario} {mode}"].append((record["effective_step"] - record["step"]) * dt_s)
    except (sqlite3.Error, json.JSONDecodeError, KeyError, ValueError):
        return {}
    return {key: {"mean": sum(v) / len(v), "max": max(v), "n": len(v)} for key, v in delays.items() if v}
