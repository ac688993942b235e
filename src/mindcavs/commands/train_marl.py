"""`mindcavs train-marl` / `mindcavs eval-marl`: train the MARL baseline from a seed and check it (composition tool)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

console = Console()


def register(app: typer.Typer) -> None:
    """Add the MARL commands to the `mindcavs` CLI."""
    app.command("train-marl")(train_marl)
    app.command("eval-marl")(eval_marl)


def train_marl(
    seed: Annotated[int, typer.Option(min=0, help="training seed (the shipped weights use 0)")] = 0,
    out: Annotated[Path, typer.Option(help="output folder: marl_policy.pt + .json, learning_curve.png, log")] = Path(
        "marl-training"
    ),
    env_steps: Annotated[int | None, typer.Option(min=1, help="decisions to train for (default: the shipped budget)")
                         ] = None,
    evaluate_after: Annotated[bool, typer.Option("--evaluate/--no-evaluate",
                                                 help="run the S1-S3 x seeds 0-9 check afterwards")] = True,
    traffic_fraction: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="share of training episodes on generated traffic (8-24 vehicles; default: the "
                               "shipped weights' 0.5)")] = None,
    safety_filter: Annotated[bool, typer.Option(
        "--safety-filter/--no-safety-filter",
        help="train with the node's safety filter between the policy and the world (the shipped weights: on)")
    ] = True,
) -> None:
    """Train the parameter-shared DQN policy; the same seed reproduces the shipped weights."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from mindcavs.marl.dqn import DQNConfig, save, train
    from mindcavs.marl.env import RandomizationParams
    from mindcavs.marl.evaluate import evaluate, meets_bar

    config = DQNConfig(seed=seed, safety_filter=safety_filter)
    if traffic_fraction is not None:
        config = replace(config, randomization=RandomizationParams(traffic_fraction=traffic_fraction))
    if env_steps is not None:
        config = replace(config, env_steps=env_steps)
    console.print(f"[bold]MARL baseline[/]: parameter-shared Double DQN, seed {seed}, {config.env_steps} decisions "
                  f"on {', '.join(config.scenarios)} (randomised) · output {out}/")
    columns = (TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[stats]}"))
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("training", total=config.env_steps, stats="")

        def on_progress(step: int, stats: dict[str, Any]) -> None:
            if step % 200 and step != config.env_steps:
                return
            val = stats["validation"]
            text = (f"ε {stats['epsilon']:.2f} · episodes {stats['episodes']} · return {stats['mean_return']:.2f}"
                    f" · success {stats['success']:.2f}")
            if val is not None:
                text += f" · val {val['success_rate']:.2f}"
            bar.update(task, completed=step, stats=text)

        result = train(config, on_progress)
    evaluation = None
    if evaluate_after:
        console.print("checking the selected weights: S1-S3 x seeds 0-9 on the World with the runtime policy ...")
        evaluation = evaluate(result.net, safety_filter=config.safety_filter)
    weights = save(result, out, evaluation)
    console.print(f"trained in {result.wall_time_s / 60:.1f} min · {result.episodes} episodes · final mean reward "
                  f"{result.final_mean_reward:.3f} · selected weights of step {result.selected_step}")
    if evaluation is not None:
        console.print(evaluation_table(evaluation))
        if not meets_bar(evaluation):
            console.print("[red]the policy does not reach the goal in 8 of 10 S1 runs[/]")
    console.print(f"weights: {weights} · learning curve: {out / 'learning_curve.png'}")


def eval_marl(
    weights: Annotated[Path | None, typer.Option(help="weights file (default: the shipped ones)")] = None,
    runs: Annotated[int, typer.Option(min=1, help="seeds 0..runs-1 per scenario")] = 10,
    out: Annotated[Path | None, typer.Option(help="write the result as JSON here")] = None,
    safety_filter: Annotated[bool, typer.Option(
        "--safety-filter/--no-safety-filter", help="put the node's safety filter between the policy and the world")
    ] = False,
) -> None:
    """Drive S1-S3 with the runtime MARL policy on the World (no services) and count goals reached."""
    from mindcavs.marl.evaluate import evaluate, meets_bar

    result = evaluate(weights, seeds=range(runs), safety_filter=safety_filter)
    console.print(evaluation_table(result))
    if out is not None:
        out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if not meets_bar(result):
        console.print("[red]below the bar: fewer than 8 of 10 S1 runs reach the goal[/]")
        raise typer.Exit(1)


def evaluation_table(result: dict[str, Any]) -> Table:
    """Goals reached and mean metrics per setting and scenario."""
    table = Table(title=f"MARL runtime policy on the World, seeds {result['seeds'][0]}-{result['seeds'][-1]}")
    for column in ("setting", "scenario", "goal reached", "time (s)", "gap viol.", "brakes 1 s", "min dist (m)"):
        table.add_column(column, justify="left" if column in ("setting", "scenario") else "right")
    for label, setting in result["settings"].items():
        for name, s in setting["scenarios"].items():
            table.add_row(label, name, f"{s['reached']}/{s['runs']}", f"{s['mean_completion_time_s']:.2f}",
                          f"{s['mean_gap_violations']:.2f}", f"{s['mean_unnecessary_braking_windowed']:.2f}",
                          f"{s['min_pair_distance_m']}")
    return table
