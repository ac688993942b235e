"""Read a recording back with rerun-sdk's own reader (`rerun.chunk.RrdReader`): entities, row counts, time ranges.

Used by the tests and by `mindcavs export-rrd` to report what a recording holds.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from .content import DECISIONS, TIMELINE_SIM_TIME, TIMELINE_STEP

TEXT = "TextLog:text"
LEVEL = "TextLog:level"
ROW_ID = "rerun.controls.RowId"


@dataclass
class RecordingSummary:
    """What a .rrd file's (first) recording holds."""

    application_id: str
    recording_id: str
    blueprints: int
    entities: set[str] = field(default_factory=set)
    static_entities: set[str] = field(default_factory=set)
    # (entity, component) -> number of temporal rows holding a value
    rows: dict[tuple[str, str], int] = field(default_factory=lambda: defaultdict(int))
    # timeline -> (min, max); sim_time in seconds, step as an integer
    time_range: dict[str, tuple[float, float]] = field(default_factory=dict)
    decisions: list[tuple[int, str, str]] = field(default_factory=list)  # (step, level, text), in step order

    def count(self, entity: str, component: str) -> int:
        return self.rows.get((entity, component), 0)

    @property
    def vehicles(self) -> set[str]:
        """Vehicle ids that have an entity under /world/vehicles."""
        prefix = "/world/vehicles/"
        return {e[len(prefix):] for e in self.entities if e.startswith(prefix) and "/" not in e[len(prefix):]}

    def as_dict(self) -> dict[str, object]:
        return {
            "recording_id": self.recording_id,
            "entities": len(self.entities | self.static_entities),
            "vehicles": sorted(self.vehicles),
            "decisions": len(self.decisions),
            "time_range": {k: list(v) for k, v in sorted(self.time_range.items())},
        }


def _seconds(value: object) -> float:
    # Duration timelines come back as pyarrow durations (datetime.timedelta) or raw nanoseconds.
    total = getattr(value, "total_seconds", None)
    return float(total()) if total is not None else float(value) / 1e9  # type: ignore[arg-type]


def summarize(path: str | Path) -> RecordingSummary:
    """Read every chunk of the file's first recording store and summarise it."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    stores = reader.recordings()
    if not stores:
        raise ValueError(f"{path}: no recording in this file")
    store = stores[0]
    summary = RecordingSummary(store.application_id, store.recording_id, blueprints=len(reader.blueprints()))
    decisions: list[tuple[int, bytes, str, str]] = []
    for chunk in reader.stream(store=store):
        entity = chunk.entity_path
        if chunk.is_static:
            summary.static_entities.add(entity)
            continue
        summary.entities.add(entity)
        batch = chunk.to_record_batch()
        columns = {name: batch.column(name).to_pylist() for name in batch.schema.names}
        for timeline in (TIMELINE_STEP, TIMELINE_SIM_TIME):
            values = [v for v in columns.get(timeline, []) if v is not None]
            if not values:
                continue
            as_float = [_seconds(v) if timeline == TIMELINE_SIM_TIME else float(v) for v in values]
            lo, hi = summary.time_range.get(timeline, (min(as_float), max(as_float)))
            summary.time_range[timeline] = (min(lo, *as_float), max(hi, *as_float))
        for name, values in columns.items():
            if ":" in name and not name.startswith("rerun."):
                summary.rows[(entity, name)] += sum(1 for v in values if v is not None)
        if entity == f"/{DECISIONS}" and TEXT in columns:
            levels = columns.get(LEVEL, [None] * len(columns[TEXT]))
            # Row ids grow with logging order: entries of one step keep the order they were logged in.
            row_ids = columns[ROW_ID]
            for step, row_id, text, level in zip(columns[TIMELINE_STEP], row_ids, columns[TEXT], levels, strict=True):
                if text is not None:
                    decisions.append((int(step), row_id, (level or [""])[0], text[0]))
    summary.decisions = [(step, level, text) for step, _, level, text in sorted(decisions)]
    return summary


def component_steps(path: str | Path, entity: str, component: str) -> list[int]:
    """Steps at which `entity` has a value for `component` (e.g. "Clear:is_recursive"), sorted."""
    from rerun.chunk import RrdReader

    steps: list[int] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        for step, value in zip(batch.column(TIMELINE_STEP).to_pylist(), batch.column(component).to_pylist(),
                               strict=True):
            if value is not None:
                steps.append(int(step))
    return sorted(steps)
