"""JSON Schema export of every wire type (`python -m mindcavs_proto.schema OUT_DIR`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter

from .audit import ActivePlan, AuditRecord
from .intent import Decision, ErrorReply, Intent, IntentRequest, Plan
from .kinematics import BSM, Observation
from .scenario import ScenarioSpec
from .sim import ArbiterStatus, Control, RunInfo, RunManifest, RunResult, TelemetryFrame, Tick

WIRE_TYPES: dict[str, Any] = {
    "BSM": BSM,
    "Observation": Observation,
    "Intent": Intent,
    "Plan": Plan,
    "IntentRequest": IntentRequest,
    "Decision": Decision,
    "ErrorReply": ErrorReply,
    "AuditRecord": AuditRecord,
    "ActivePlan": ActivePlan,
    "Control": Control,
    "Tick": Tick,
    "TelemetryFrame": TelemetryFrame,
    "RunInfo": RunInfo,
    "RunManifest": RunManifest,
    "RunResult": RunResult,
    "ArbiterStatus": ArbiterStatus,
    "Scenario": ScenarioSpec,
}


def json_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schema (draft 2020-12, as pydantic emits it) of every wire type, by name."""
    return {name: TypeAdapter(t).json_schema() for name, t in WIRE_TYPES.items()}


def export(out_dir: Path) -> list[Path]:
    """Write one `<Name>.schema.json` per wire type into `out_dir`; return the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, schema in json_schemas().items():
        path = out_dir / f"{name}.schema.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        paths.append(path)
    return paths


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("schemas")
    for p in export(target):
        print(p)
