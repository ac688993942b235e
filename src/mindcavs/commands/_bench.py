"""The shared `mindcavs bench` command group: each benchmark module adds its command to `bench_app`."""

from __future__ import annotations

import typer

bench_app = typer.Typer(
    no_args_is_help=True, help="Benchmarks that print their numbers (JSON with --json); not timed tests."
)
_attached: set[int] = set()


def attach(app: typer.Typer) -> typer.Typer:
    """Add the `bench` group to `app` once (several benchmark modules call this); returns the group."""
    if id(app) not in _attached:
        app.add_typer(bench_app, name="bench")
        _attached.add(id(app))
    return bench_app
