"""Optional `mindcavs` sub-commands: every module here with `register(app: typer.Typer)` is added to the CLI."""

from __future__ import annotations

import importlib
import pkgutil

import typer


def register_all(app: typer.Typer) -> None:
    """Import each module of this package and let it add its commands (kept lazy: heavy imports inside them)."""
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(app)
