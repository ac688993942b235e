"""Vehicle-agent settings (env prefix AGENT_), read once at start."""

from __future__ import annotations

import re

from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

VEHICLE_ID_PATTERN = r"^[A-Za-z0-9_-]{1,32}$"


class AgentSettings(ZenohSettings):
    """Which vehicle(s) this process drives and how long it waits for the edge."""

    model_config = SettingsConfigDict(env_prefix="AGENT_")

    vehicle_id: str = Field(default="V1", pattern=VEHICLE_ID_PATTERN, description="Vehicle this agent drives")
    vehicles: str = Field(
        default="", description="Comma-separated vehicles this one process drives instead of vehicle_id (each its "
        "own participant: own liveliness token, own key from keys_dir); empty: just vehicle_id"
    )
    zenoh_login_per_vehicle: bool = Field(
        default=False, description="Log every hosted vehicle in to the router as itself (user = its id, password "
        "from keys_dir's participants/<id>.zenoh-password), each in a Zenoh session of its own: for a router with "
        "access control, which admits a vehicle's messages only from its own login"
    )
    keys_dir: str = Field(
        default="", description="A `mindcavs keys init` folder: each hosted vehicle's key and certificate come from "
        "participants/<id>.*, the trust bundle from trust.json (instead of key_file, cert_file, trust_bundle)"
    )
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
    worker_threads: int = Field(
        default=4, ge=0,
        description="Threads that run the hosted vehicles' steps, each vehicle always on the same one, in turn; "
        "0: a thread per vehicle (one hosted vehicle always has its own)",
    )

    @field_validator("vehicles")
    @classmethod
    def _vehicle_list(cls, value: str) -> str:
        ids = [v.strip() for v in value.split(",") if v.strip()]
        bad = [v for v in ids if not re.fullmatch(VEHICLE_ID_PATTERN, v)]
        if bad:
            raise ValueError(f"vehicle ids must match {VEHICLE_ID_PATTERN}: {', '.join(bad)}")
        if len(set(ids)) != len(ids):
            raise ValueError("a vehicle is listed twice")
        return ",".join(ids)

    @property
    def hosted_vehicle_ids(self) -> list[str]:
        """The vehicles this process drives: `vehicles` when set, else the one `vehicle_id`."""
        return self.vehicles.split(",") if self.vehicles else [self.vehicle_id]
