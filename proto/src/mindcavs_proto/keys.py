"""Key-expression builders: the only place where Zenoh key strings are spelled (variable chunks last)."""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "mindcavs/@v1"
SERVICES = ("sim-conductor", "vehicle-agent", "mec-arbiter", "cloud-audit", "rerun-bridge")


def _chunk(value: str, what: str) -> str:
    if not value or any(c in value for c in "/*$?#@ "):
        raise ValueError(f"{what} {value!r} is not a valid key-expression chunk")
    return value


@dataclass(frozen=True)
class Keys:
    """All key expressions of one region (one MEC coverage area)."""

    region: str = "local"

    def __post_init__(self) -> None:
        _chunk(self.region, "region")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.region}"

    def bsm(self, vehicle_id: str) -> str:
        return f"{self.prefix}/bsm/{_chunk(vehicle_id, 'vehicle id')}"

    def bsm_all(self) -> str:
        return f"{self.prefix}/bsm/*"

    def intent(self, vehicle_id: str) -> str:
        return f"{self.prefix}/intent/{_chunk(vehicle_id, 'vehicle id')}"

    def intent_all(self) -> str:
        return f"{self.prefix}/intent/*"

    def arbiter_request(self, vehicle_id: str) -> str:
        return f"{self.prefix}/arbiter/request/{_chunk(vehicle_id, 'vehicle id')}"

    def arbiter_request_all(self) -> str:
        return f"{self.prefix}/arbiter/request/*"

    def arbiter_replay(self) -> str:
        """Queryable where the arbiter re-decides a recorded request (AuditRecord -> Decision)."""
        return f"{self.prefix}/arbiter/replay"

    def arbiter_batch_decided(self) -> str:
        """Where the arbiter announces each decided batch and its directives (BatchDecided)."""
        return f"{self.prefix}/arbiter/batch-decided"

    def arbiter_handover(self) -> str:
        """Where the region's arbiter publishes, each step, its plans that reach a neighbouring region."""
        return f"{self.prefix}/arbiter/handover"

    def arbiter_status(self) -> str:
        return f"{self.prefix}/arbiter/status"

    def control(self, vehicle_id: str) -> str:
        return f"{self.prefix}/control/{_chunk(vehicle_id, 'vehicle id')}"

    def control_all(self) -> str:
        return f"{self.prefix}/control/*"

    def tick(self) -> str:
        return f"{self.prefix}/sim/tick"

    def telemetry(self, run_id: str | None = None) -> str:
        """One run's telemetry frames; without a run id, the wildcard over every run (for subscribers)."""
        return f"{self.prefix}/telemetry/{_chunk(run_id, 'run id') if run_id else '*'}"

    def manifest(self, run_id: str) -> str:
        return f"{self.prefix}/runs/manifest/{_chunk(run_id, 'run id')}"

    def manifest_all(self) -> str:
        return f"{self.prefix}/runs/manifest/*"

    def run_result(self, run_id: str) -> str:
        return f"{self.prefix}/runs/result/{_chunk(run_id, 'run id')}"

    def run_result_all(self) -> str:
        return f"{self.prefix}/runs/result/*"

    def audit(self, mec_id: str) -> str:
        return f"{self.prefix}/audit/{_chunk(mec_id, 'MEC id')}"

    def audit_all(self) -> str:
        return f"{self.prefix}/audit/*"

    def audit_ack(self, mec_id: str) -> str:
        """Where the cloud publishes (and answers queries for) what it stored of one MEC's chain."""
        return f"{self.prefix}/audit-ack/{_chunk(mec_id, 'MEC id')}"

    def audit_checkpoint(self, mec_id: str) -> str:
        """Where a MEC publishes the signed head of its chain (SignedCheckpoint)."""
        return f"{self.prefix}/audit-checkpoint/{_chunk(mec_id, 'MEC id')}"

    def audit_checkpoint_all(self) -> str:
        return f"{self.prefix}/audit-checkpoint/*"

    def audit_ack_all(self) -> str:
        return f"{self.prefix}/audit-ack/*"

    def alive(self, service: str, instance: str) -> str:
        if service not in SERVICES:
            raise ValueError(f"unknown service {service!r}; known: {', '.join(SERVICES)}")
        return f"{self.prefix}/alive/{service}/{_chunk(instance, 'instance')}"

    def alive_all(self, service: str | None = None) -> str:
        return f"{self.prefix}/alive/{service}/*" if service else f"{self.prefix}/alive/**"


def handover_all_regions() -> str:
    """Every region's `arbiter_handover()` (a region's arbiter listens to it from its start, before any run)."""
    return f"{ROOT}/*/arbiter/handover"


def region_of(key_expr: object) -> str:
    """The region chunk of a concrete key (`mindcavs/@v1/<region>/...`)."""
    return str(key_expr).split("/")[2]


def region_mec_id(region: str) -> str:
    """The MEC id of a region's arbiter when the road has several regions (its audit chain, keys, liveliness)."""
    return f"mec-{_chunk(region, 'region')}"


def handover_signer(key_expr: object) -> str:
    """Who may sign the boundary plans on a concrete handover key: its region's MEC. "" (nobody) for a key whose
    region chunk is no valid region name, so a receiver refuses it instead of failing."""
    try:
        return region_mec_id(region_of(key_expr))
    except (ValueError, IndexError):
        return ""


def last_chunk(key_expr: object) -> str:
    """The rightmost chunk of a concrete key (e.g. the vehicle id of a control key)."""
    return str(key_expr).rsplit("/", 1)[-1]
