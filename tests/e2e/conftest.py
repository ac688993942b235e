"""E2E helpers: run the real `mindcavs` launcher as a subprocess and inspect what it left."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))
PIDS_LINE = re.compile(r"processes: (.+)")


def parse_pids(output: str) -> dict[str, int]:
    """The `name=pid` pairs the launcher prints once every process has started."""
    match = PIDS_LINE.search(output)
    assert match, f"launcher printed no process list:\n{output}"
    return {name: int(pid) for name, pid in (pair.split("=") for pair in match.group(1).strip().split(", "))}


def alive(pid: int) -> bool:
    """True when `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def run_mindcavs(*args: str, timeout_s: float = 240) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run([MINDCAVS, *args], capture_output=True, text=True, timeout=timeout_s, env=env)


def read_results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def read_frames(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture
def launch():
    return run_mindcavs
