"""Run outputs: manifest, telemetry.jsonl and the results.json contract (no Zenoh here)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from mindcavs_proto import RunManifest, ScenarioSpec, TelemetryFrame, run_id

from .domain.metrics import summarize

VERSIONED_PACKAGES = (
    "mindcavs-proto",
    "mindcavs-sim-conductor",
    "mindcavs-vehicle-agent",
    "mindcavs-mec-arbiter",
    "highway-env",
    "eclipse-zenoh",
    "numpy",
    "pydantic",
)


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that decide a run's behaviour."""
    versions = {}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def config_hash(scenario: ScenarioSpec, mode: str) -> str:
    """SHA-256 over the canonical scenario and mode: equal hashes mean equal experiment configuration."""
    payload = json.dumps({"scenario": scenario.model_dump(mode="json"), "mode": mode}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def build_manifest(scenario: ScenarioSpec, mode: str, seed: int, fault: str = "") -> RunManifest:
    return RunManifest(
        run_id=run_id(scenario.name, mode, seed),
        scenario=scenario.name,
        mode=mode,  # type: ignore[arg-type]
        seed=seed,
        dt_s=scenario.dt_s,
        package_versions=package_versions(),
        config_hash=config_hash(scenario, mode),
        scenario_spec=scenario,
        fault=fault,
    )


def write_telemetry(path: Path, frames: Iterable[TelemetryFrame]) -> None:
    """One compact JSON object per frame; byte-identical for identical frames."""
    with path.open("w", encoding="utf-8") as fh:
        for frame in frames:
            fh.write(frame.model_dump_json(exclude_none=True))
            fh.write("\n")


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temp file + rename) so a reader never sees half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    tmp.replace(path)


def finished_run_ids(out_dir: Path) -> set[str]:
    """Run ids recorded in out_dir/results.json whose telemetry file is present (what a resume keeps)."""
    try:
        runs = json.loads((out_dir / "results.json").read_text(encoding="utf-8")).get("runs", [])
    except (OSError, json.JSONDecodeError, AttributeError):
        return set()
    return {r["run_id"] for r in runs if (out_dir / r["run_id"] / "telemetry.jsonl").is_file()}


def merge_results(results_path: Path, new_runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Add runs to results.json, replacing earlier entries with the same run_id, and recompute the summary."""
    runs: list[dict[str, Any]] = []
    if results_path.is_file():
        try:
            runs = json.loads(results_path.read_text(encoding="utf-8")).get("runs", [])
        except (json.JSONDecodeError, AttributeError):
            runs = []
    replaced = {r["run_id"] for r in new_runs}
    runs = [r for r in runs if r.get("run_id") not in replaced] + list(new_runs)
    results = {"runs": runs, "summary": summarize(runs)}
    write_json(results_path, results)
    return results
