"""Conductor settings (env prefix CONDUCTOR_), read once at start."""

from __future__ import annotations

from pathlib import Path

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from .domain.faults import FaultSpecError, parse_faults

BUILT_MODES = ("ia", "fcfs", "marl", "mind")
ALL_MODES = ("ia", "fcfs", "marl", "mind")


class ConductorSettings(ZenohSettings):
    """What the conductor runs and how long it waits for its peers."""

    model_config = SettingsConfigDict(env_prefix="CONDUCTOR_")

    scenario: str = Field(default="S2", description="Built-in scenario name (S1, S2, S3) or path to a scenario TOML")
    mode: str = Field(default="mind", description="Coordination mode: ia, fcfs, marl or mind")
    runs: int = Field(default=1, ge=1, description="Number of runs; run i uses seed + i")
    seed: int = Field(default=0, ge=0, description="Seed of the first run")
    out_dir: Path = Field(default=Path("runs"), description="Folder for results.json and one folder per run")
    resume: bool = Field(
        default=False,
        description="Keep runs already in out_dir/results.json (with their telemetry) instead of redoing them",
    )
    control_timeout_s: float = Field(
        default=5.0, gt=0, description="Wall-clock wait for a vehicle's control before it is marked failed"
    )
    start_timeout_s: float = Field(
        default=60.0, gt=0, description="Wall-clock wait for agents (and arbiter) to be alive"
    )
    status_timeout_s: float = Field(default=3.0, gt=0, description="Wall-clock wait for the arbiter's status answer")
    batch_notice_timeout_s: float = Field(
        default=5.0, gt=0,
        description="Mind mode: wall-clock wait for the arbiter's notice that a batch is decided (its directives)",
    )

    hold_on_arbiter_loss: bool = Field(
        default=True,
        description="Mind/fcfs: hold the clock (publish no tick) while no mec-arbiter liveliness token is present, "
        "so a restart's duration cannot change the run",
    )
    arbiter_hold_timeout_s: float = Field(
        default=120.0, gt=0,
        description="Wall-clock bound of one hold; after it the run goes on without its arbiter (logged)",
    )

    fault: str = Field(
        default="",
        description="Declared faults in sim time, comma-separated, e.g. arbiter-down@20s:3s (the arbiter is "
        "unreachable from 20 s for 3 s: no request reaches it, none is answered); empty: none",
    )

    @field_validator("fault")
    @classmethod
    def _readable_faults(cls, value: str) -> str:
        try:
            parse_faults(value)
        except FaultSpecError as exc:
            raise ValueError(str(exc)) from None
        return value

    @field_validator("mode")
    @classmethod
    def _known_mode(cls, value: str) -> str:
        if value not in ALL_MODES:
            raise ValueError(f"must be one of {', '.join(ALL_MODES)}")
        return value
