"""Settings of the mec-arbiter service, read once at start from ARBITER_* environment variables."""

from __future__ import annotations

import hashlib
import json
from importlib import metadata
from pathlib import Path
from typing import Literal

from mindcavs_proto import LANE_CHANGE_S, MAX_ACCEL_MPS2, VEHICLE_LENGTH_M, region_mec_id
from mindcavs_proto.settings import ZenohSettings
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from .domain import LATENCY_PROFILES, MAX_CANDIDATES, ArbiterLimits, JointPolicy, LatencyParams

# Settings that change decisions; they make up the config_version stamped on every audit record.
DECISION_SETTINGS = (
    "reasoner",
    "joint_revision",
    "joint_budget",
    "joint_max_decel_mps2",
    "ack_latency_s",
    "plan_latency_s",
    "nack_latency_s",
    "latency_jitter_s",
    "d_safe_m",
    "accel_limit_mps2",
    "max_horizon_s",
    "lane_change_s",
    "speed_tolerance_mps",
    "min_headway_s",
    "vehicle_length_m",
    "position_margin_m",
    "max_revision_extension_s",
    "max_candidates",
    "llm_url",
    "llm_model",
    "llm_max_tokens",
    "llm_timeout_s",
)


class ArbiterSettings(ZenohSettings):
    """MEC arbiter configuration (env prefix ARBITER_, e.g. ARBITER_MEC_ID, ARBITER_ZENOH_CONNECT)."""

    model_config = SettingsConfigDict(env_prefix="ARBITER_")

    mec_id: str = Field(default="mec-1", description="This MEC's id: audit key chunk, record ids, liveliness")
    mec_region: str | None = Field(
        default=None,
        description="The MEC region this arbiter serves, one of the scenario's [regions] names: its request, "
        "status, batch-notice and handover keys are under mindcavs/@v1/<mec_region>/ (default: the region)",
    )
    handover_wait_s: float = Field(
        default=5.0, gt=0,
        description="Max wall time a decision waits for a neighbouring region's boundary plans of the step it "
        "needs (longer while that neighbour's arbiter is not alive, up to handover_hold_s)",
    )
    handover_hold_s: float = Field(
        default=120.0, gt=0, description="Max wall time to wait for a neighbouring region's arbiter to come back",
    )
    reasoner: Literal["rules", "llm"] = Field(
        default="rules", description="Arbitration reasoner: rules (deterministic search) or llm (chat endpoint)"
    )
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
    latency_profile: Literal["paper-vlm", "rules-5g"] = Field(
        default="paper-vlm",
        description="Modelled latency profile: paper-vlm (the paper's VLM figures, Table I) or rules-5g (uplink "
        "10 ms + the rules reasoner's 20 ms budget + downlink 10 ms, rounded up to whole 0.1 s steps, no jitter); "
        "the four latency settings below, when set, override the profile's values",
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
    accel_limit_mps2: float = Field(
        default=MAX_ACCEL_MPS2, gt=0, description="Acceleration bound (both directions) of plans and occupancy"
    )
    max_horizon_s: float = Field(default=120.0, gt=0, description="Longest intent horizon / plan duration accepted")
    lane_change_s: float = Field(
        default=LANE_CHANGE_S, gt=0, description="Time a lane change occupies both lanes in the occupancy model"
    )
    speed_tolerance_mps: float = Field(
        default=0.25, ge=0, description="Slack on the per-primitive speed-change feasibility check (sensor noise)"
    )
    min_headway_s: float = Field(
        default=0.8,
        ge=0,
        description="Same-lane following: centre distance >= vehicle length + this * follower speed",
    )
    vehicle_length_m: float = Field(default=VEHICLE_LENGTH_M, gt=0, description="Vehicle length in the headway rule")
    position_margin_m: float = Field(
        default=0.5, ge=0, description="Model-error margin added to the Euclidean and headway thresholds"
    )
    max_revision_extension_s: float = Field(
        default=10.0, ge=0, description="How much longer than the intent's horizon a revised plan may last"
    )
    max_candidates: int = Field(
        default=MAX_CANDIDATES, ge=1, le=1024, description="Most candidate revisions validated per request"
    )
    joint_revision: bool = Field(
        default=True, description="Mind mode: ask a blocking vehicle to yield when no plan of the requester passes"
    )
    joint_budget: int = Field(
        default=2, ge=0, le=60, description="Most directives one vehicle is given per 60 s of sim time"
    )
    joint_max_decel_mps2: float = Field(
        default=2.0, gt=0, le=2.0, description="Comfort bound of a yield's modelled deceleration (at most 2 m/s^2)"
    )
    llm_url: str = Field(
        default="http://127.0.0.1:8000/v1",
        description="OpenAI-compatible base URL (…/v1) or full …/chat/completions URL of the llm reasoner",
    )
    llm_model: str = Field(default="gpt-4o-mini", description="Model name sent to the llm endpoint")
    llm_api_key: SecretStr = Field(default=SecretStr(""), description="Bearer token for the llm endpoint (optional)")
    llm_timeout_s: float = Field(default=2.0, gt=0, description="Wall-clock bound of one llm call; then rules")
    llm_max_tokens: int = Field(default=400, ge=16, le=8192, description="Token bound of one llm answer")
    resend_interval_s: float = Field(
        default=2.0,
        gt=0,
        description="While cloud-audit is alive, resend spooled records not acknowledged within this many seconds",
    )
    resend_rate_per_s: float = Field(
        default=2000.0, gt=0, description="Most audit records resent per second (a resend never floods the link)"
    )
    checkpoint_every_records: int = Field(
        default=100, ge=1, description="Publish a signed checkpoint of the audit chain after this many records"
    )
    checkpoint_interval_s: float = Field(
        default=5.0, gt=0, description="... or after this many seconds with new records (and at each run's end)"
    )
    state_dir: Path | None = Field(
        default=None,
        description="Folder of the durable state (journal of D and audit chain position, audit spool); unset = none",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="Logging level")

    @field_validator("mec_id", "mec_region")
    @classmethod
    def _key_chunk(cls, value: str | None) -> str | None:
        if value is not None and (not value or any(c in value for c in "/*$?#@ ")):
            raise ValueError("must be a non-empty key-expression chunk (no / * $ ? # @ or spaces)")
        return value

    @model_validator(mode="after")
    def _region_mec_id(self) -> ArbiterSettings:
        # neighbours accept a region's boundary plans only from mec-<region>, and the access rules name it so
        if self.mec_region is not None and self.mec_id != region_mec_id(self.mec_region):
            raise ValueError(f"ARBITER_MEC_ID {self.mec_id!r} cannot serve ARBITER_MEC_REGION {self.mec_region!r}: "
                             f"a region's MEC is {region_mec_id(self.mec_region)!r}")
        return self

    @property
    def served_region(self) -> str:
        """The key-expression region of this arbiter's own endpoints (its MEC region, else the road's)."""
        return self.mec_region or self.region

    def limits(self) -> ArbiterLimits:
        """Validator limits; d_safe_m here is only the fallback when the scenario's value is not used."""
        return ArbiterLimits(
            d_safe_m=self.d_safe_m if self.d_safe_m is not None else ArbiterLimits().d_safe_m,
            accel_limit_mps2=self.accel_limit_mps2,
            max_horizon_s=self.max_horizon_s,
            lane_change_s=self.lane_change_s,
            speed_tolerance_mps=self.speed_tolerance_mps,
            min_headway_s=self.min_headway_s,
            vehicle_length_m=self.vehicle_length_m,
            position_margin_m=self.position_margin_m,
            max_revision_extension_s=self.max_revision_extension_s,
        )

    def joint(self) -> JointPolicy:
        return JointPolicy(
            enabled=self.joint_revision, budget=self.joint_budget, max_decel_mps2=self.joint_max_decel_mps2
        )

    def latency(self) -> LatencyParams:
        """The profile's latencies, each replaced by its setting where that was given explicitly."""
        profile = LATENCY_PROFILES[self.latency_profile]
        given = self.model_fields_set
        return LatencyParams(
            ack_s=self.ack_latency_s if "ack_latency_s" in given else profile.ack_s,
            plan_s=self.plan_latency_s if "plan_latency_s" in given else profile.plan_s,
            nack_s=self.nack_latency_s if "nack_latency_s" in given else profile.nack_s,
            jitter_s=self.latency_jitter_s if "latency_jitter_s" in given else profile.jitter_s,
        )

    def config_version(self) -> str:
        """Package version plus a short hash of every decision-relevant setting, e.g. `0.1.0+3f2a9c1d0b7e`."""
        try:
            version = metadata.version("mindcavs-mec-arbiter")
        except metadata.PackageNotFoundError:
            version = "0+unknown"
        relevant = {name: getattr(self, name) for name in DECISION_SETTINGS}
        # The latencies in force, so a profile changes the version exactly when it changes a latency.
        latency = self.latency()
        relevant.update(ack_latency_s=latency.ack_s, plan_latency_s=latency.plan_s, nack_latency_s=latency.nack_s,
                        latency_jitter_s=latency.jitter_s)
        if self.reasoner != "llm":  # the llm settings only matter to the llm reasoner
            relevant = {k: v for k, v in relevant.items() if not k.startswith("llm_")}
        digest = hashlib.sha256(json.dumps(relevant, sort_keys=True).encode("utf-8")).hexdigest()[:12]
        return f"{version}+{digest}"
