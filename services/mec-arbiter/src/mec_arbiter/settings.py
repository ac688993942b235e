"""Settings of the mec-arbiter service, read once at start from ARBITER_* environment variables."""

from __future__ import annotations

import hashlib
import json
from importlib import metadata
from pathlib import Path
from typing import Literal

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from .domain import LANE_CHANGE_S, ArbiterLimits, LatencyParams

# Settings that change decisions; they make up the config_version stamped on every audit record.
DECISION_SETTINGS = (
    "reasoner",
    "ack_latency_s",
    "plan_latency_s",
    "nack_latency_s",
    "latency_jitter_s",
    "d_safe_m",
    "accel_limit_mps2",
    "max_horizon_s",
    "lane_change_s",
    "speed_tolerance_mps",
)


class ArbiterSettings(ZenohSettings):
    """MEC arbiter configuration (env prefix ARBITER_, e.g. ARBITER_MEC_ID, ARBITER_ZENOH_CONNECT)."""

    model_config = SettingsConfigDict(env_prefix="ARBITER_")

    mec_id: str = Field(default="mec-1", description="This MEC's id: audit key chunk, record ids, liveliness")
    reasoner: Literal["rules"] = Field(default="rules", description="Arbitration reasoner (rules: validator-based)")
    batch_wait_s: float = Field(
        default=2.0, gt=0, description="Max wall time to wait for a request a tick lists but that has not arrived"
    )
    unknown_run_wait_s: float = Field(
        default=1.0,
        ge=0,
        description="How long a request for a run not seen yet is held (its first tick may still be on the way) "
        "before it is answered unknown_run",
    )
    unlisted_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="Wall time after which a held request that no tick listed is answered NACK (e.g. the run ended)",
    )
    ack_latency_s: float = Field(default=0.335, ge=0, description="Modelled end-to-end latency of an ACK (sim time)")
    plan_latency_s: float = Field(default=0.690, ge=0, description="Modelled end-to-end latency of a PLAN (sim time)")
    nack_latency_s: float = Field(default=0.335, ge=0, description="Modelled end-to-end latency of a NACK (sim time)")
    latency_jitter_s: float = Field(
        default=0.03, ge=0, description="Half-width of the uniform, run-seeded jitter added to each modelled latency"
    )
    d_safe_m: float | None = Field(
        default=None, gt=0, description="Minimum longitudinal gap in a shared lane; unset = the scenario's d_safe_m"
    )
    accel_limit_mps2: float = Field(default=6.0, gt=0, description="Acceleration bound (both directions) of plans")
    max_horizon_s: float = Field(default=120.0, gt=0, description="Longest intent horizon / plan duration accepted")
    lane_change_s: float = Field(
        default=LANE_CHANGE_S, gt=0, description="Time a lane change occupies both lanes in the occupancy model"
    )
    speed_tolerance_mps: float = Field(
        default=0.25, ge=0, description="Slack on the per-primitive speed-change feasibility check (sensor noise)"
    )
    state_dir: Path | None = Field(
        default=None,
        description="Folder where the audit chain position (next seq, last hash) survives restarts; unset = none",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="Logging level")

    @field_validator("mec_id")
    @classmethod
    def _key_chunk(cls, value: str) -> str:
        if not value or any(c in value for c in "/*$?#@ "):
            raise ValueError("must be a non-empty key-expression chunk (no / * $ ? # @ or spaces)")
        return value

    def limits(self) -> ArbiterLimits:
        """Validator limits; d_safe_m here is only the fallback when the scenario's value is not used."""
        return ArbiterLimits(
            d_safe_m=self.d_safe_m if self.d_safe_m is not None else ArbiterLimits().d_safe_m,
            accel_limit_mps2=self.accel_limit_mps2,
            max_horizon_s=self.max_horizon_s,
            lane_change_s=self.lane_change_s,
            speed_tolerance_mps=self.speed_tolerance_mps,
        )

    def latency(self) -> LatencyParams:
        return LatencyParams(
            ack_s=self.ack_latency_s,
            plan_s=self.plan_latency_s,
            nack_s=self.nack_latency_s,
            jitter_s=self.latency_jitter_s,
        )

    def config_version(self) -> str:
        """Package version plus a short hash of every decision-relevant setting, e.g. `0.1.0+3f2a9c1d0b7e`."""
        try:
            version = metadata.version("mindcavs-mec-arbiter")
        except metadata.PackageNotFoundError:
            version = "0+unknown"
        relevant = {name: getattr(self, name) for name in DECISION_SETTINGS}
        digest = hashlib.sha256(json.dumps(relevant, sort_keys=True).encode("utf-8")).hexdigest()[:12]
        return f"{version}+{digest}"
