"""export-rrd: a recording rebuilt from the audit store alone has the live bridge's entities and decisions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import typer
from mindcavs_proto import RunManifest, TelemetryFrame, VehicleTelemetry
from rerun_bridge.export import ExportError, export_run
from rerun_bridge.readback import component_steps, summarize
from rerun_bridge.synthetic import SyntheticRun
from sqlalchemy import Column, Float, Integer, MetaData, Table, Text, create_engine, insert
from typer.testing import CliRunner

from mindcavs.commands import rerun_cmds


def manifest_of(run: SyntheticRun) -> RunManifest:
    scenario = run.info.scenario
    return RunManifest(run_id=run.run_id, scenario=scenario.name, mode=run.info.mode, seed=run.info.seed,
                       dt_s=scenario.dt_s, package_versions={"mindcavs-proto": "test"}, config_hash="0" * 64,
                       scenario_spec=scenario)


def frames_of(run: SyntheticRun) -> list[TelemetryFrame]:
    """What the conductor stores per step: vehicle states plus the status of that step's control."""
    status = {(c.step, c.vehicle_id): c.status for c in run.controls}
    return [
        TelemetryFrame(step=t.step, sim_time_s=t.sim_time_s, vehicles=tuple(
            VehicleTelemetry(vehicle_id=b.vehicle_id, x_m=b.x_m, y_m=b.y_m, speed_mps=b.speed_mps, lane=b.lane,
                             heading_rad=b.heading_rad, status=status.get((t.step, b.vehicle_id)))
            for b in t.bsms))
        for t in run.ticks
    ]


def write_store(path: Path, run: SyntheticRun, *, telemetry: bool) -> str:
    """An audit store holding the run, with only the columns export reads (runs, audit_records, telemetry_frames)."""
    engine = create_engine(f"sqlite:///{path}")
    md = MetaData()
    runs = Table("runs", md, Column("run_id", Text, primary_key=True), Column("scenario", Text),
                 Column("mode", Text), Column("seed", Integer), Column("manifest", Text), Column("created", Float))
    records = Table("audit_records", md, Column("record_id", Text, primary_key=True), Column("run_id", Text),
                    Column("body", Text))
    tables = [runs, records]
    if telemetry:
        frames = Table("telemetry_frames", md, Column("id", Integer, primary_key=True), Column("run_id", Text),
                       Column("step", Integer), Column("body", Text))
        tables.append(frames)
    md.create_all(engine, tables=tables)
    with engine.begin() as conn:
        manifest = manifest_of(run)
        conn.execute(insert(runs).values(run_id=run.run_id, scenario=manifest.scenario, mode=manifest.mode,
                                         seed=manifest.seed, manifest=manifest.model_dump_json(), created=0.0))
        # Stored in reverse: export must order decisions itself.
        for r in reversed(run.audits):
            body = json.dumps(r.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
            conn.execute(insert(records).values(record_id=r.record_id, run_id=r.run_id, body=body))
        if telemetry:
            for f in frames_of(run):
                conn.execute(insert(frames).values(run_id=run.run_id, step=f.step, body=f.model_dump_json()))
    engine.dispose()
    return f"sqlite:///{path}"


def test_export_matches_the_live_recording(make_bridge, s1_run, tmp_path):
    bridge = make_bridge()
    bridge.handle(manifest_of(s1_run))
    for message in s1_run.in_order():
        bridge.handle(message)
    live = summarize(bridge.closed[0])
    url = write_store(tmp_path / "audit.sqlite", s1_run, telemetry=True)
    result = export_run(url, s1_run.run_id, tmp_path / "export.rrd")
    exported = summarize(result.path)
    assert result.decisions == len(s1_run.audits) and result.frames == len(s1_run.ticks)
    assert exported.entities == live.entities
    assert exported.static_entities == live.static_entities
    assert exported.decisions == live.decisions
    assert exported.time_range == live.time_range
    assert exported.vehicles == {"V1", "V2"}
    for entity in ("/status/V1", "/status/V2"):
        assert component_steps(result.path, entity, "StateChange:state") == component_steps(
            bridge.closed[0], entity, "StateChange:state")


def test_export_without_telemetry_draws_vehicles_from_the_audit_observations(s1_run, tmp_path):
    url = write_store(tmp_path / "audit.sqlite", s1_run, telemetry=False)
    result = export_run(url, s1_run.run_id, tmp_path / "export.rrd")
    summary = summarize(result.path)
    assert result.telemetry_source == "audit observations"
    assert len(summary.decisions) == len(s1_run.audits)
    assert summary.vehicles == {"V1", "V2"}
    assert [level for _, level, _ in summary.decisions] == [r.kind for r in s1_run.audits]


def test_export_of_an_unknown_run_names_the_runs_that_are_stored(s1_run, tmp_path):
    url = write_store(tmp_path / "audit.sqlite", s1_run, telemetry=False)
    with pytest.raises(ExportError, match=f"runs stored: {s1_run.run_id}"):
        export_run(url, "S9-mind-s0", tmp_path / "x.rrd")
    with pytest.raises(ExportError, match="no SQLite database"):
        export_run(f"sqlite:///{tmp_path / 'missing.sqlite'}", s1_run.run_id, tmp_path / "x.rrd")


def test_export_rrd_command(s1_run, tmp_path):
    app = typer.Typer()
    rerun_cmds.register(app)
    app.command("noop")(lambda: None)  # with two commands typer keeps the sub-command name on the line
    url = write_store(tmp_path / "audit.sqlite", s1_run, telemetry=True)
    out = tmp_path / "rec" / "s1.rrd"
    result = CliRunner().invoke(app, ["export-rrd", s1_run.run_id, "--db", url, "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert f"{len(s1_run.audits)} decisions" in result.output
    assert len(summarize(out).decisions) == len(s1_run.audits)
    failed = CliRunner().invoke(app, ["export-rrd", "nope", "--db", url, "--out", str(out)])
    assert failed.exit_code == 1 and "no manifest" in failed.output


def test_export_reads_the_cloud_audit_store_schema(s1_run, tmp_path):
    """Against the real store (written by cloud-audit itself), so a schema change there shows up here."""
    try:
        from cloud_audit.store import AuditStore
    except Exception as exc:  # the service is being reworked in parallel; its store is the contract
        pytest.skip(f"cloud_audit.store not importable: {exc}")
    url = f"sqlite:///{tmp_path / 'audit.sqlite'}"
    with AuditStore(url) as store:
        store.upsert_run(manifest_of(s1_run))
        store.append_records(s1_run.audits)
        add_frames = getattr(store, "add_frames", None)
        if add_frames is not None:
            add_frames(s1_run.run_id, frames_of(s1_run))
    result = export_run(url, s1_run.run_id, tmp_path / "export.rrd")
    summary = summarize(result.path)
    assert len(summary.decisions) == len(s1_run.audits)
    if add_frames is not None:
        assert result.telemetry_source == "telemetry_frames"
        assert summary.time_range["step"] == (0, s1_run.ticks[-1].step)
