"""Where the bridge's recordings go (`BRIDGE_RERUN`): a file always, and a viewer for spawn / connect."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_SPAWN_PORT = 9876


class SinkError(ValueError):
    """A `--rerun` / BRIDGE_RERUN value that is not save, spawn or connect=HOST:PORT."""


@dataclass(frozen=True)
class SinkSpec:
    """Where recordings go: always the run's recording.rrd, plus a viewer for spawn / connect."""

    mode: str  # save | spawn | connect
    url: str | None = None  # gRPC proxy URL of the viewer for spawn / connect

    @classmethod
    def parse(cls, value: str, spawn_port: int = DEFAULT_SPAWN_PORT) -> SinkSpec:
        """`save`, `spawn`, `connect=HOST:PORT` or `connect=rerun+http://HOST:PORT/proxy`."""
        if value == "save":
            return cls("save")
        if value == "spawn":
            return cls("spawn", f"rerun+http://127.0.0.1:{spawn_port}/proxy")
        if value.startswith("connect="):
            target = value.removeprefix("connect=").strip()
            if target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
                return cls("connect", target)
            host, _, port = target.rpartition(":")
            if host and port.isdigit():
                return cls("connect", f"rerun+http://{host}:{port}/proxy")
        raise SinkError(f"{value!r}: use save, spawn, or connect=HOST:PORT")

    def sinks(self, path: Path) -> list[Any]:
        import rerun as rr

        sinks: list[Any] = [rr.FileSink(str(path))]
        if self.url is not None:
            sinks.append(rr.GrpcSink(self.url))
        return sinks
