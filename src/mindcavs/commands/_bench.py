"""The shared `mindcavs bench` command group: each benchmark module adds its command to `bench_app`."""

from __future__ import annotations

import os
import time
from typing import Any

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


def python_reference_ms() -> float:
    """Best of 5 of a fixed pure-Python loop: how fast this machine runs Python right now.

    Every service is Python, so its timings scale with this figure; it lets runs made on different days
    (or machines, or under other load) be compared.
    """
    best = float("inf")
    for _ in range(5):
        started = time.perf_counter()
        total = 0
        for i in range(200_000):
            total += i % 7
        best = min(best, time.perf_counter() - started)
    return round(best * 1000.0, 2)


def machine() -> dict[str, Any]:
    """What every benchmark prints about the machine it ran on: CPUs, load and the Python reference time."""
    return {
        "cpus": os.cpu_count(),
        "loadavg_1m": round(os.getloadavg()[0], 2),
        "python_reference_ms": python_reference_ms(),
    }
