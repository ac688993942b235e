"""Settings of the rerun-bridge service, read once at start from BRIDGE_* environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from .sink import DEFAULT_SPAWN_PORT, SinkSpec

DEFAULT_LINGER_S = 10.0  # [s] wall time a finished run's recording waits for its RunResult before closing
DEFAULT_NICENESS = 10  # the bridge yields the CPU to the simulation's processes


class BridgeSettings(ZenohSettings):
    """Rerun bridge configuration (env prefix BRIDGE_, e.g. BRIDGE_OUT_DIR, BRIDGE_RERUN, BRIDGE_ZENOH_CONNECT)."""

    model_config = SettingsConfigDict(env_prefix="BRIDGE_")

    out_dir: Path = Field(default=Path("runs"), description="Recordings go to OUT_DIR/<run_id>/recording.rrd")
    rerun: str = Field(
        default="save", description="save | spawn | connect=HOST:PORT (a viewer as well; the file is always saved)"
    )
    spawn_port: int = Field(default=DEFAULT_SPAWN_PORT, gt=0, lt=65536, description="Viewer port for rerun=spawn")
    linger_s: float = Field(
        default=DEFAULT_LINGER_S, ge=0, description="Wall time after a run's final tick to wait for its RunResult"
    )
    niceness: int = Field(
        default=DEFAULT_NICENESS, ge=0, le=19, description="Niceness increment (lower CPU priority than the simulation)"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="Logging level")

    @field_validator("rerun")
    @classmethod
    def _known_sink(cls, value: str) -> str:
        SinkSpec.parse(value)  # SinkError is a ValueError: the setting is named in the error
        return value

    def sink(self) -> SinkSpec:
        return SinkSpec.parse(self.rerun, self.spawn_port)
