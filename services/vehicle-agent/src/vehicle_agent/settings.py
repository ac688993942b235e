"""Vehicle-agent settings (env prefix AGENT_), read once at start."""

from __future__ import annotations

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field
from pydantic_settings import SettingsConfigDict


class AgentSettings(ZenohSettings):
    """Which vehicle this process drives and how long it waits for the edge."""

    model_config = SettingsConfigDict(env_prefix="AGENT_")

    vehicle_id: str = Field(default="V1", pattern=r"^[A-Za-z0-9_-]{1,32}$", description="Vehicle this agent drives")
    goal: str | None = Field(
        default=None, description="Goal phrase overriding the scenario's (e.g. 'move to the rightmost lane')"
    )
    delta_max_s: float = Field(
        default=1.0, gt=0, description="Δmax: largest acceptable arbitration latency (sim time) before fallback"
    )
    reply_wait_wall_s: float = Field(
        default=2.0, gt=0, description="Wall-clock wait for an arbiter reply that is due before falling back"
    )
    perception_noise_x_m: float = Field(
        default=0.3, ge=0, description="σ of the noise on other vehicles' perceived position along the road"
    )
    perception_noise_speed_mps: float = Field(
        default=0.15, ge=0, description="σ of the noise on other vehicles' perceived speed"
    )
    sensor_range_m: float = Field(default=100.0, gt=0, description="Range of local perception")
    retry_backoff_s: float = Field(
        default=1.0, gt=0, description="Wait (sim time) before a new request after a NACK, timeout or fallback"
    )
    fcfs_retry_jitter_s: float = Field(
        default=1.0, ge=0, description="fcfs: extra back-off, uniform in [0, this], drawn from the run seed"
    )
    preload_marl: bool = Field(
        default=False, description="Import the MARL policy (and torch, several seconds) at start instead of at step 0"
    )
