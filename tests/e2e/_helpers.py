"""Helpers of the end-to-end tests: the launcher's printed process list, process liveness, reading its output."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

MINDCAVS = str(Path(sys.executable).with_name("mindcavs"))
ENV = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}


def parse_pids(output: str) -> dict[str, int]:
    """The `name=pid` pairs the launcher prints once every process has started (the console may wrap them)."""
    assert "processes:" in output, f"launcher printed no process list:\n{output}"
    listing = output.split("processes:", 1)[1].split("All services alive", 1)[0]
    return {name: int(pid) for name, pid in re.findall(r"([\w-]+)=(\d+)", listing)}


def alive(pid: int) -> bool:
    """True when `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def run_mindcavs(*args: str, timeout_s: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([MINDCAVS, *args], capture_output=True, text=True, timeout=timeout_s, env=ENV)


def start_mindcavs(*args: str) -> subprocess.Popen[str]:
    """`mindcavs ARGS` in the background, stdout and stderr merged, read line by line with `read_until`."""
    return subprocess.Popen([MINDCAVS, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)


def wait_for_log(path: Path, text: str, timeout_s: float = 120) -> None:
    """Until the log file `path` (a service's, under the launcher's logs/) contains `text`."""
    deadline = time.monotonic() + timeout_s
    while not path.exists() or text not in path.read_text(errors="replace"):
        assert time.monotonic() < deadline, f"no {text!r} in {path}"
        time.sleep(0.01)


def wait_for_decision(path: Path, from_step: int, timeout_s: float = 120) -> int:
    """Until the arbiter log `path` shows a batch decided at `from_step` or later; returns that step.

    (Not one exact step: which steps carry requests moves whenever the policies or the arbiter change.)"""
    deadline = time.monotonic() + timeout_s
    while True:
        text = path.read_text(errors="replace") if path.exists() else ""
        steps = [int(m) for m in re.findall(r"step (\d+): decided", text)]
        later = [n for n in steps if n >= from_step]
        if later:
            return later[0]
        assert time.monotonic() < deadline, f"no decision at step >= {from_step} in {path}"
        time.sleep(0.01)


def read_until(proc: subprocess.Popen[str], marker: str, timeout_s: float = 90) -> str:
    """Everything `proc` printed up to and including the line with `marker`."""
    seen = ""
    deadline = time.monotonic() + timeout_s
    while marker not in seen:
        assert time.monotonic() < deadline, f"no {marker!r} in:\n{seen}"
        line = proc.stdout.readline()
        assert line, f"the command ended before {marker!r}:\n{seen}"
        seen += line
    return seen
