"""`mindcavs scenario generate`: write a seeded traffic scenario (explicit vehicles) to a TOML file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console()
scenario_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Scenario files.")


def register(app: typer.Typer) -> None:
    app.add_typer(scenario_app, name="scenario")


@scenario_app.command("generate")
def generate(
    vehicles: Annotated[int, typer.Option(min=1, help="number of vehicles")],
    out: Annotated[Path, typer.Option(help="the scenario TOML file to write")],
    connected_share: Annotated[float, typer.Option(min=0.0, max=1.0, help="share of connected vehicles (the "
                                                   "rest is background traffic, highway-env IDM/MOBIL)")] = 1.0,
    goal_share: Annotated[float, typer.Option(min=0.0, max=1.0, help="share of connected vehicles with a lane "
                                              "goal")] = 0.5,
    lanes: Annotated[int, typer.Option(min=2, max=8, help="number of lanes")] = 4,
    seed: Annotated[int, typer.Option(min=0, help="seed of the layout, speeds, connectivity and goals")] = 0,
    jitter_position_m: Annotated[float, typer.Option(min=0.0, help="[jitter] bound on each run's position "
                                                     "offset (0 with the speed bound: no jitter table)")] = 1.0,
    jitter_speed_mps: Annotated[float, typer.Option(min=0.0, help="[jitter] bound on each run's speed offset")] = 0.3,
    regions: Annotated[int, typer.Option(min=1, max=16, help="MEC regions along the road, one arbiter each "
                                         "([regions]; 1: the road's one arbiter)")] = 1,
    region_overlap_m: Annotated[float, typer.Option(min=0.0, help="how far past a boundary plans are handed "
                                                    "to the neighbouring region")] = 100.0,
    stop_at_goals: Annotated[bool, typer.Option(help="end each run once every goal holds (the paper's scenarios) "
                                                "instead of always running timeout_s")] = False,
) -> None:
    """Write a physically sensible highway scenario: safe same-lane headways, lanes staggered beyond d_safe."""
    from ..traffic import TrafficParams, to_toml
    from ..traffic import generate as generate_scenario

    params = TrafficParams(vehicles=vehicles, connected_share=connected_share, goal_share=goal_share, lanes=lanes,
                           seed=seed, jitter_position_m=jitter_position_m, jitter_speed_mps=jitter_speed_mps,
                           regions=regions, region_overlap_m=region_overlap_m, stop_at_goals=stop_at_goals)
    try:
        spec = generate_scenario(params)
    except ValueError as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from None
    command = (f"mindcavs scenario generate --vehicles {vehicles} --connected-share {connected_share} "
               f"--goal-share {goal_share} --lanes {lanes} --seed {seed} --jitter-position-m {jitter_position_m} "
               f"--jitter-speed-mps {jitter_speed_mps}"
               + (f" --regions {regions} --region-overlap-m {region_overlap_m}" if regions > 1 else "")
               + (" --stop-at-goals" if stop_at_goals else "")
               + f" --out {out.name}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(to_toml(spec, command), encoding="utf-8")
    background = sum(1 for v in spec.vehicles if not v.connected)
    console.print(f"Wrote {out}: {spec.name}, {len(spec.vehicles)} vehicles ({background} background), "
                  f"{len(spec.target_vehicle_ids)} with a goal. Run it: mindcavs run --scenario {out}")
