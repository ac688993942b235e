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
    seed: Annotated[int | None, typer.Option(min=0, help="seed of the first run (default: 0; traffic suite: "
                                             "100, seeds never used in development)")] = None,
    scenarios: Annotated[str, typer.Option(help="comma-separated scenarios (paper suite)")] = "S1,S2,S3",
    modes: Annotated[str | None, typer.Option(help="comma-separated modes (default: every built mode)")] = None,
    rerun: Annotated[str, typer.Option(help="Rerun recording per run: save | off")] = "off",
    suite: Annotated[str, typer.Option(help="paper: Table I over --scenarios | traffic: generated traffic at "
                                       "several densities and connected shares")] = "paper",
    densities: Annotated[str, typer.Option(help="traffic suite: comma-separated vehicle counts")] = "8,16,32",
    shares: Annotated[str, typer.Option(help="traffic suite: comma-separated connected shares")] = "1.0,0.5",
) -> None:
    """Run every scenario x mode x seed on local stacks (resumable): the paper's Table I, or the traffic suite."""
    from ..launcher import BUILT_MODES

    wanted_modes = [m.strip() for m in modes.split(",") if m.strip()] if modes else list(BUILT_MODES)
    unknown = [m for m in wanted_modes if m not in ALL_MODES]
    if unknown:
        console.print(f"[red]error:[/] unknown mode(s) {', '.join(unknown)}; choose from {', '.join(ALL_MODES)}")
        raise typer.Exit(2)
    missing = [m for m in wanted_modes if m not in BUILT_MODES]
    if missing:
        console.print(f"[red]error:[/] mode(s) {', '.join(missing)} not built yet (built: {', '.join(BUILT_MODES)})")
        raise typer.Exit(2)
    if suite == "traffic":
        _traffic_suite(runs, out, seed, wanted_modes, rerun, densities, shares)
    elif suite == "paper":
        _paper_suite(runs, out, 0 if seed is None else seed, scenarios, wanted_modes, rerun)
    else:
        console.print(f"[red]error:[/] --suite {suite!r}: choose paper or traffic")
        raise typer.Exit(2)


def _paper_suite(runs: int, out: Path, seed: int, scenarios: str, wanted_modes: list[str], rerun: str) -> None:
    """The paper's Table I: S1-S3 (or --scenarios) x modes x seeds on one stack."""
    from ..evaluation.report import load_results, write_figures, write_report, write_tables
    from ..launcher import Experiment, install_sigterm_as_interrupt

    experiments = []
    for name in (s.strip() for s in scenarios.split(",") if s.strip()):
        spec = load_scenario(name)
        experiments += [Experiment(name, spec, mode, runs, seed) for mode in wanted_modes]
    install_sigterm_as_interrupt()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    _run_resumably(experiments, out, rerun)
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


def _parse_list(option: str, text: str, kind: type) -> list:
    try:
        values = [kind(part.strip()) for part in text.split(",") if part.strip()]
    except ValueError:
        values = []
    if not values:
        console.print(f"[red]error:[/] {option} {text!r}: give a comma-separated list of numbers")
        raise typer.Exit(2)
    return values


def _traffic_suite(runs: int, out: Path, seed: int | None, wanted_modes: list[str], rerun: str, densities: str,
                   shares: str) -> None:
    """Generated traffic: densities x connected shares x seeds, every mode; one stack per density (its agents)."""
    # the conductor's own rule for which runs a resume keeps (a pure file reader, no Zenoh)
    from sim_conductor.runfiles import finished_run_ids

    from ..evaluation import traffic_suite as ts
    from ..evaluation.report import load_results
    from ..launcher import Experiment, install_sigterm_as_interrupt

    density_list = _parse_list("--densities", densities, int)
    share_list = _parse_list("--shares", shares, float)
    bad = [d for d in density_list if d < 1] + [p for p in share_list if not 0.0 <= p <= 1.0]
    if bad:
        console.print(f"[red]error:[/] --densities must be >= 1 and --shares in [0, 1]; got {bad}")
        raise typer.Exit(2)
    first_seed = ts.FIRST_SEED if seed is None else seed
    cells = ts.suite_cells(density_list, share_list, runs, first_seed)
    out.mkdir(parents=True, exist_ok=True)
    paths = ts.write_scenarios(cells, out / "scenarios")
    install_sigterm_as_interrupt()
    started = time.perf_counter()
    done = finished_run_ids(out)
    wanted: set[str] = set()
    ran_something = False
    for density in density_list:
        experiments = []
        for cell in (c for c in cells if c.vehicles == density):
            spec = load_scenario(paths[cell])
            for mode in wanted_modes:
                experiment = Experiment(str(paths[cell].resolve()), spec, mode, 1, cell.seed)
                wanted.update(experiment.run_ids)
                if not set(experiment.run_ids) <= done:
                    experiments.append(experiment)
        if not experiments:
            console.print(f"[dim]{density} vehicles: every run is already in {out}[/]")
            continue
        console.print(f"[bold]Traffic suite[/] · {density} vehicles · {len(experiments)} runs to do")
        ran_something = True
        _run_resumably(experiments, out, rerun)
    wall_s = time.perf_counter() - started
    suite_file = out / "traffic_suite.json"
    try:  # a resumed suite reports the time of every invocation that ran something, not only of this one
        earlier_s = float(json.loads(suite_file.read_text(encoding="utf-8")).get("wall_s", 0.0))
    except (OSError, json.JSONDecodeError, AttributeError, TypeError, ValueError):
        earlier_s = 0.0
    total_wall_s = earlier_s + wall_s if ran_something else earlier_s
    results = load_results(out / "results.json")
    suite_runs = [r for r in results["runs"] if r["run_id"] in wanted]
    summary = ts.summarize_suite(suite_runs)
    groups = [{"vehicles": d, "connected_share": p, "modes": by_mode} for (d, p), by_mode in summary.items()]
    suite_file.write_text(json.dumps({"wall_s": round(total_wall_s, 1), "runs": suite_runs, "summary": groups},
                                     indent=2) + "\n", encoding="utf-8")
    md, csv_path = ts.write_tables(summary, out)
    figures = ts.write_figures(summary, out)
    report = ts.write_report(suite_runs, summary, out, wall_s=total_wall_s,
                             seeds=sorted({c.seed for c in cells}), figures=figures)
    console.print(f"{len(suite_runs)} runs ({wall_s:.0f} s this time). Wrote {md}, {csv_path}, {report} and "
                  f"{', '.join(str(f) for f in figures)}")


def _run_resumably(experiments: list, out: Path, rerun: str) -> None:
    """Run the experiments on one local stack, keeping runs already in `out`; exit 1 or 130 on failure or Ctrl-C."""
    from ..launcher import LaunchError, plan_launch, run_stack

    try:
        run_stack(plan_launch(experiments, out, resume=True, rerun=rerun), experiments, out, console)
    except LaunchError as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        console.print("[yellow]interrupted; finished runs are kept and a re-run resumes from them[/]")
        raise typer.Exit(130) from None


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
