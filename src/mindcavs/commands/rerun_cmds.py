"""`mindcavs export-rrd`: rebuild a run's Rerun recording from the audit store alone."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console()


def export_rrd(
    run_id: Annotated[str, typer.Argument(help="run id, e.g. S1-mind-s0")],
    db: Annotated[str, typer.Option(help="audit store URL, e.g. sqlite:///runs/s1/audit.sqlite")],
    out: Annotated[Path, typer.Option(help="recording file to write (.rrd); overwritten")],
) -> None:
    """Rebuild RUN_ID's recording (road, decisions, plans, vehicles) from the audit store into OUT."""
    from rerun_bridge.export import ExportError, export_run  # rerun is heavy: import on use

    try:
        result = export_run(db, run_id, out)
    except ExportError as exc:
        console.print(f"[red]error:[/] {exc}", highlight=False)
        raise typer.Exit(1) from None
    console.print(
        f"{result.path}: {result.decisions} decisions, {result.frames} frames (vehicles from "
        f"{result.telemetry_source}). Open it with: rerun {result.path}",
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    """Add `export-rrd` to the `mindcavs` CLI."""
    app.command("export-rrd")(export_rrd)
