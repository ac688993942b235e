"""Fixtures of the security tests: the arbiter node tests' real arbiter process and wire helpers, reused."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path


def _load(name: str, relative: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / relative)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


arbiter_fixtures = _load("arbiter_node_fixtures", "integration/mec_arbiter/conftest.py")
e2e_helpers = _load("e2e_helpers", "e2e/_helpers.py")  # the launcher as the end-to-end tests run it

# the fixtures, under their own names (pytest finds them in this module's namespace)
arbiter_process = arbiter_fixtures.arbiter_process
wire = arbiter_fixtures.wire
s1_run = arbiter_fixtures.s1_run
spaced_run = arbiter_fixtures.spaced_run
