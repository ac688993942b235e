"""Fixtures of the security tests: the arbiter node tests' real arbiter process and wire helpers, reused."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "arbiter_node_fixtures", Path(__file__).parents[1] / "integration" / "mec_arbiter" / "conftest.py"
)
arbiter_fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = arbiter_fixtures  # dataclasses look their module up there
_spec.loader.exec_module(arbiter_fixtures)

# the fixtures, under their own names (pytest finds them in this module's namespace)
arbiter_process = arbiter_fixtures.arbiter_process
wire = arbiter_fixtures.wire
s1_run = arbiter_fixtures.s1_run
spaced_run = arbiter_fixtures.spaced_run
