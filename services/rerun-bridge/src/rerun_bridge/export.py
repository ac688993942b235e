"""Rebuild a run's recording from the audit store alone (`mindcavs export-rrd`), with the live bridge's content.

The store is read with SQLAlchemy Core straight from its tables, reflected from the database (so this
works across the store's schema versions without importing the cloud-audit service):

- `runs.manifest` — the RunManifest JSON (scenario, mode, seed): road geometry, vehicles, thresholds;
- `audit_records.body` — each AuditRecord's canonical JSON: decisions, proposed and approved plans;
- `telemetry_frames.body` — TelemetryFrame JSON per step, when the store has that table: vehicle
  poses, speeds and minimum distance at 10 Hz. Without it, vehicles are drawn from the observation
  snapshots inside the audit records (the requester and its perceived neighbours at submission).

Vehicle status comes from the telemetry frames (`VehicleTelemetry.status`); from observation snapshots
it is unknown, and those boxes are drawn in the neutral colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mindcavs_proto import AuditRecord, RunManifest, TelemetryFrame
from sqlalchemy import MetaData, Table, create_engine, select
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import NoSuchTableError, SQLAlchemyError

from .content import Proposal, RunRecorder, observation_vehicles, open_recording


class ExportError(RuntimeError):
    """The store cannot be read or does not hold the run; the message says which and lists what it holds."""


@dataclass(frozen=True)
class StoredRun:
    """Everything the store holds of one run."""

    manifest: RunManifest
    records: list[AuditRecord]
    frames: list[TelemetryFrame]
    has_telemetry_table: bool


@dataclass(frozen=True)
class ExportResult:
    path: Path
    run_id: str
    decisions: int
    frames: int
    telemetry_source: str  # "telemetry_frames" | "audit observations"


def _engine(database_url: str) -> Engine:
    url = make_url(database_url)
    if url.drivername in ("postgresql", "postgres"):
        url = url.set(drivername="postgresql+psycopg")  # the driver the project ships with
    if url.get_backend_name() == "sqlite" and url.database and not Path(url.database).is_file():
        raise ExportError(f"no SQLite database at {url.database}")
    return create_engine(url)


def _table(engine: Engine, name: str) -> Table | None:
    try:
        return Table(name, MetaData(), autoload_with=engine)
    except NoSuchTableError:
        return None


def load_run(database_url: str, run_id: str) -> StoredRun:
    """Read a run's manifest, audit records (in decision order) and telemetry frames from the store."""
    try:
        engine = _engine(database_url)
    except ExportError:
        raise
    except (SQLAlchemyError, ImportError, ValueError) as exc:
        raise ExportError(f"cannot open {database_url}: {exc}") from None
    try:
        runs, records_t = _table(engine, "runs"), _table(engine, "audit_records")
        if runs is None or records_t is None:
            raise ExportError(f"{engine.url.render_as_string(hide_password=True)} is not an audit store "
                              "(no runs / audit_records tables)")
        telemetry_t = _table(engine, "telemetry_frames")
        with engine.connect() as conn:
            manifest_json = conn.execute(select(runs.c.manifest).where(runs.c.run_id == run_id)).scalar()
            if manifest_json is None:
                known = sorted(conn.execute(select(runs.c.run_id)).scalars())
                raise ExportError(f"run {run_id!r} has no manifest in the store; runs stored: "
                                  + (", ".join(known) if known else "none"))
            bodies = list(conn.execute(select(records_t.c.body).where(records_t.c.run_id == run_id)).scalars())
            frame_bodies: list[str] = []
            if telemetry_t is not None:
                frame_bodies = list(conn.execute(
                    select(telemetry_t.c.body).where(telemetry_t.c.run_id == run_id).order_by(telemetry_t.c.step)
                ).scalars())
    except SQLAlchemyError as exc:
        raise ExportError(f"cannot read the store: {' '.join(str(exc).split())}") from None
    finally:
        engine.dispose()
    records = sorted((AuditRecord.model_validate_json(b) for b in bodies), key=lambda r: (r.step, r.mec_id, r.seq))
    frames = [TelemetryFrame.model_validate_json(b) for b in frame_bodies]
    return StoredRun(RunManifest.model_validate_json(manifest_json), records, frames, telemetry_t is not None)


def write_recording(stored: StoredRun, out: Path) -> ExportResult:
    """Log a stored run with the shared RunRecorder into `out` (overwritten)."""
    import rerun as rr

    manifest = stored.manifest
    scenario = manifest.scenario_spec
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = open_recording(manifest.run_id, [rr.FileSink(str(out))], scenario)
    try:
        recorder = RunRecorder(rec, manifest.run_id, scenario, mode=manifest.mode, seed=manifest.seed,
                               manifest=manifest)
        # Events in sim-time order, as the bridge sees them: frame k, then proposals of k, then decisions of k.
        events: list[tuple[int, int, int, object]] = []
        if stored.frames:
            events += [(f.step, 0, i, f) for i, f in enumerate(stored.frames)]
        else:
            snapshots: dict[int, dict[str, object]] = {}
            for r in stored.records:
                for v in observation_vehicles(r.observation):
                    snapshots.setdefault(r.observation.step, {}).setdefault(v.vehicle_id, v)
            events += [(step, 0, 0, (step, list(vs.values()))) for step, vs in sorted(snapshots.items())]
        events += [(r.observation.step, 1, i, Proposal(r.vehicle_id, r.request_id, r.observation.step,
                                                       r.observation.sim_time_s, r.plan, r.observation))
                   for i, r in enumerate(stored.records)]
        events += [(r.step, 2, i, r) for i, r in enumerate(stored.records)]
        for step, _, _, event in sorted(events, key=lambda e: e[:3]):
            if isinstance(event, TelemetryFrame):
                statuses = {v.vehicle_id: v.status for v in event.vehicles}
                for vehicle_id, status in statuses.items():
                    if status is not None:
                        recorder.status(vehicle_id, event.step, status)
                recorder.frame(event.step, event.sim_time_s, event.vehicles, statuses)
            elif isinstance(event, tuple):
                recorder.frame(step, step * scenario.dt_s, event[1])  # type: ignore[arg-type]
            elif isinstance(event, Proposal):
                recorder.proposal(event)
            elif isinstance(event, AuditRecord):
                recorder.decision(event)
        recorder.close()
    finally:
        rec.disconnect()
    return ExportResult(out, manifest.run_id, recorder.decisions, recorder.frames,
                        "telemetry_frames" if stored.frames else "audit observations")


def export_run(database_url: str, run_id: str, out: Path) -> ExportResult:
    """Rebuild `run_id`'s recording from the store at `database_url` into `out`."""
    return write_recording(load_run(database_url, run_id), out)
