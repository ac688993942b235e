"""Synthetic but valid audit streams (sealed hash chains) and run manifests for tests, benchmarks and demos."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from mindcavs_proto import (
    GENESIS_HASH,
    ActivePlan,
    AuditCheckpoint,
    AuditRecord,
    DecisionKind,
    Intent,
    Observation,
    Plan,
    PlanPrimitive,
    ReachLaneGoal,
    RunManifest,
    RunResult,
    SceneGrid,
    SignedAuditRecord,
    SignedCheckpoint,
    TelemetryFrame,
    ValidatorVerdict,
    VehicleTelemetry,
    load_scenario,
    seal,
)
from mindcavs_proto.security import Role, Signer, TrustRoot, Verifier, generate_key, message_digest, record_digest

DT_S = 0.1  # [s] the conductor's step
KINDS: tuple[DecisionKind, ...] = ("ACK", "PLAN", "NACK")


def sample_manifest(run_id: str, scenario: str = "S1", mode: str = "mind", seed: int = 0) -> RunManifest:
    """A manifest for a run of a built-in scenario."""
    spec = load_scenario(scenario)
    return RunManifest(
        run_id=run_id,
        scenario=spec.name,
        mode=mode,  # type: ignore[arg-type]
        seed=seed,
        dt_s=spec.dt_s,
        package_versions={"mindcavs-proto": "0.1.0", "mindcavs-cloud-audit": "0.1.0"},
        config_hash="0" * 16,
        scenario_spec=spec,
    )


def _observation(vehicle_id: str, step: int) -> Observation:
    return Observation(
        vehicle_id=vehicle_id,
        step=step,
        sim_time_s=step * DT_S,
        x_m=20.0 + 11.1 * step * DT_S,
        y_m=0.0,
        heading_rad=0.0,
        speed_mps=11.1,
        lane=1,
        scene=SceneGrid(cell_length_m=5.0, behind_m=20.0, ahead_m=40.0, rows=("....E.......", "..x.........")),
    )


def sample_records(
    run_id: str,
    count: int,
    mec_id: str = "mec-1",
    start_seq: int = 0,
    prev_hash: str = GENESIS_HASH,
    vehicle_ids: tuple[str, ...] = ("V1", "V2"),
) -> list[AuditRecord]:
    """`count` sealed records of one MEC chained from `prev_hash`; kinds cycle ACK, PLAN, NACK."""
    records: list[AuditRecord] = []
    proposed = Plan(primitives=(PlanPrimitive(target_lane=2, speed_mps=11.1, hold_s=3.0),))
    revised = Plan(
        primitives=(
            PlanPrimitive(target_lane=1, speed_mps=10.0, hold_s=1.0),
            PlanPrimitive(target_lane=2, speed_mps=11.1, hold_s=3.0),
        )
    )
    for i in range(count):
        seq = start_seq + i
        step = seq + 1
        vehicle_id = vehicle_ids[i % len(vehicle_ids)]
        kind = KINDS[i % len(KINDS)]
        approved = {"ACK": proposed, "PLAN": revised, "NACK": None}[kind]
        verdict = (
            ValidatorVerdict(ok=True)
            if approved
            else ValidatorVerdict(ok=False, reasons=("gap below d_safe",), conflicts_with=("V9",))
        )
        context = (
            ActivePlan(
                vehicle_id="V9",
                request_id="r-ctx",
                plan=proposed,
                start_step=0,
                start_sim_time_s=0.0,
                start_x_m=0.0,
                start_lane=2,
                start_speed_mps=11.1,
            ),
        )
        record = AuditRecord(
            record_id=f"{mec_id}:{seq}",  # the arbiter's own format
            mec_id=mec_id,
            seq=seq,
            run_id=run_id,
            request_id=f"{run_id}-{vehicle_id}-{step}",
            vehicle_id=vehicle_id,
            kind=kind,
            step=step,
            sim_time_s=step * DT_S,
            effective_step=step + 4,
            wall_time_unix_s=1_700_000_000.0 + seq * 0.013,
            arbitration_latency_ms=0.25,
            reasoner="rules",
            config_version="test",
            intent=Intent(goal=ReachLaneGoal(lane=2), maneuver="lane_change_right", horizon_s=5.0),
            plan=proposed,
            approved_plan=approved,
            observation=_observation(vehicle_id, step),
            rationale=f"{kind} for {vehicle_id}",
            verdict=verdict,
            context=context if kind != "ACK" else (),
            prev_hash=prev_hash,
        )
        sealed = seal(record)
        records.append(sealed)
        prev_hash = sealed.hash
    return records


def sample_frames(run_id: str, count: int, vehicle_ids: tuple[str, ...] = ("V1", "V2")) -> list[TelemetryFrame]:
    """`count` 10 Hz telemetry frames from step 0 (the run id is not part of a frame: it is its key's)."""
    del run_id  # kept for symmetry with the other samples: frames of every run look alike
    return [
        TelemetryFrame(
            step=step,
            sim_time_s=round(step * DT_S, 9),
            vehicles=tuple(
                VehicleTelemetry(
                    vehicle_id=vid,
                    x_m=20.0 + 6.0 * i + 11.1 * step * DT_S,
                    y_m=4.0 * i,
                    speed_mps=11.1,
                    lane=i + 1,
                    heading_rad=0.0,
                    status="cruising",
                )
                for i, vid in enumerate(vehicle_ids)
            ),
        )
        for step in range(count)
    ]


def sample_result(run_id: str, scenario: str = "S1", mode: str = "mind", seed: int = 0) -> RunResult:
    """A finished run's metrics as the conductor publishes them."""
    return RunResult(
        run_id=run_id,
        scenario=scenario,
        mode=mode,  # type: ignore[arg-type]
        seed=seed,
        completed=True,
        completion_time_s=12.3,
        gap_violations=0,
        unnecessary_braking=0,
        unnecessary_braking_windowed=1,
        min_pair_distance_m=7.2,
        decisions={"ACK": 2, "PLAN": 1, "NACK": 0},
        steps=124,
    )


@dataclass(frozen=True)
class SampleTrust:
    """A root with a MEC's and cloud-audit's identities, in memory (tests, benchmarks)."""

    root: TrustRoot
    mec: Signer
    cloud: Signer
    others: list[Signer] = field(default_factory=list)

    def verifier(self) -> Verifier:
        """A verifier knowing every certificate issued so far (as a deployment's trust bundle would)."""
        certs = [self.mec.certificate, self.cloud.certificate, *(s.certificate for s in self.others)]
        return Verifier(self.root.certificate, certs)

    def signer_for(self, subject: str, role: Role = Role.MEC) -> Signer:
        """Another participant of the same deployment (a valid key of another role or id)."""
        key = generate_key()
        signer = Signer(key, self.root.issue(subject, role, key.public_key(), lifetime_s=86_400))
        self.others.append(signer)
        return signer


def sample_trust(mec_id: str = "mec-1") -> SampleTrust:
    root = TrustRoot.generate(lifetime_s=86_400)
    mec_key, cloud_key = generate_key(), generate_key()  # the algorithm new key sets use
    return SampleTrust(
        root,
        Signer(mec_key, root.issue(mec_id, Role.MEC, mec_key.public_key(), lifetime_s=86_400)),
        Signer(cloud_key, root.issue("cloud-audit", Role.CLOUD_AUDIT, cloud_key.public_key(), lifetime_s=86_400)),
    )


def sign_records(records: list[AuditRecord], signer: Signer) -> list[SignedAuditRecord]:
    """Each record in its envelope, signed over its hash (what the arbiter publishes)."""
    return [SignedAuditRecord(envelope=signer.sign("audit-record", record_digest(r.hash)), record=r) for r in records]


def sign_checkpoint(record: AuditRecord, signer: Signer, final: bool = False) -> SignedCheckpoint:
    """The MEC's signed checkpoint of its chain at `record` (gap-free from seq 0)."""
    cp = AuditCheckpoint(mec_id=record.mec_id, seq=record.seq, head_hash=record.hash, count=record.seq + 1,
                         run_id=record.run_id, final=final, wall_time_unix_s=time.time())
    return SignedCheckpoint(envelope=signer.sign("audit-checkpoint", message_digest(cp)), checkpoint=cp)
