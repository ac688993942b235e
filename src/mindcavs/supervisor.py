"""Process supervisor: starts services as OS processes, restarts the survivable ones, and tears all down.

This module composes services as processes only (it never imports them), like compose does.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("mindcavs")

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if the launcher dies, so no process outlives it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


@dataclass
class ServiceSpec:
    """How to start one service process."""

    name: str
    argv: list[str]
    env: Mapping[str, str] = field(default_factory=dict)
    restart: bool = False
    max_restarts: int = 3


@dataclass
class _Running:
    spec: ServiceSpec
    process: subprocess.Popen[bytes]
    log_path: Path
    restarts: int = 0


class ServiceDied(RuntimeError):
    """A service that the run cannot go on without has exited."""


class Supervisor:
    """Owns every child process; `stop_all` (also via context manager) leaves none behind."""

    def __init__(self, log_dir: Path, base_env: Mapping[str, str] | None = None) -> None:
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self._base_env = dict(base_env if base_env is not None else os.environ)
        self._running: dict[str, _Running] = {}
        self.events: list[str] = []

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop_all()

    def start(self, spec: ServiceSpec) -> None:
        """Start one service; its stdout and stderr go to `<log_dir>/<name>.log`."""
        log_path = self.log_dir / f"{spec.name}.log"
        env = {**self._base_env, **spec.env, "PYTHONUNBUFFERED": "1"}
        with log_path.open("ab") as log_file:
            process = subprocess.Popen(
                spec.argv, env=env, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True, preexec_fn=_die_with_parent,
            )
        previous = self._running.get(spec.name)
        self._running[spec.name] = _Running(spec, process, log_path, previous.restarts if previous else 0)

    def pid(self, name: str) -> int:
        return self._running[name].process.pid

    def pids(self) -> dict[str, int]:
        return {name: r.process.pid for name, r in self._running.items()}

    def poll(self, on_event: Callable[[str], None] | None = None) -> dict[str, int]:
        """Check every child once: restart survivable dead ones; return {name: exit code} of dead others."""
        dead: dict[str, int] = {}
        for name, running in list(self._running.items()):
            code = running.process.poll()
            if code is None:
                continue
            if running.spec.restart and running.restarts < running.spec.max_restarts:
                running.restarts += 1
                message = f"{name} exited with code {code}; restarting ({running.restarts}/{running.spec.max_restarts})"
                self._report(message, on_event)
                self.start(running.spec)
                self._running[name].restarts = running.restarts
            else:
                dead[name] = code
        return dead

    def wait_exit(self, name: str) -> int | None:
        return self._running[name].process.poll()

    def log_tail(self, name: str, lines: int = 15) -> str:
        """The last lines a service wrote (to show why it died)."""
        try:
            text = self._running[name].log_path.read_text(encoding="utf-8", errors="replace")
        except (KeyError, OSError):
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def forget(self, name: str) -> None:
        """Stop supervising a process that has ended normally."""
        self._running.pop(name, None)

    def stop(self, name: str, grace_s: float) -> None:
        """SIGTERM one child and wait up to `grace_s` for it (SIGKILL after that); no-op if it is not running."""
        running = self._running.pop(name, None)
        if running is None or running.process.poll() is not None:
            return
        running.process.send_signal(signal.SIGTERM)
        try:
            running.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self._report(f"{name} did not stop within {grace_s:.0f} s; killed", None)
            running.process.kill()
            running.process.wait()

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child (newest first), wait up to `grace_s`, then SIGKILL what is left.

        The oldest child (the router everything talks through) goes last, once the others have stopped:
        services flush on SIGTERM (cloud-audit stores what it has received) and need the wire up for that.
        """
        running = list(self._running.values())
        self._running.clear()
        for phase in (running[1:][::-1], running[:1]):
            for r in phase:
                if r.process.poll() is None:
                    try:
                        r.process.send_signal(signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + grace_s
            for r in phase:
                try:
                    r.process.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self._report(f"{r.spec.name} did not stop within {grace_s:.0f} s; killed", None)
                    r.process.kill()
                    r.process.wait()

    def _report(self, message: str, on_event: Callable[[str], None] | None) -> None:
        self.events.append(message)
        log.warning(message)
        if on_event:
            on_event(message)


def python_module(module: str, *args: str) -> list[str]:
    """argv running `python -m module` with this interpreter (the .venv one)."""
    return [sys.executable, "-m", module, *args]
