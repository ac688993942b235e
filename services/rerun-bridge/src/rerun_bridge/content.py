"""What a run recording contains: one `RunRecorder` logs the same entities for the live bridge and for export-rrd.

Entity tree (timelines `step` and `sim_time`; static data has no time):

    /run                              static  TextDocument: scenario, mode, seed, vehicles, thresholds, manifest
    /world/road/edges|separators|exit static  LineStrips2D: lane lines (Lane 1 = leftmost, at y = 0)
    /world/road/lane_numbers          static  Points2D labelled "Lane n"; /world/road/exit_label "Exit · Lane 5"
    /world/road/regions/boundaries|overlap|labels  static (scenarios with MEC regions): where regions meet
    /world/camera                     Transform3D following the vehicles (origin of the road view)
    /world/vehicles/<vid>             LineStrips2D: oriented box, coloured by status, labelled id · speed · lane
    /world/vehicles/<vid>/label       Points2D: the same label, drawn beside the box
    /world/plans/<vid>/proposed       LineStrips2D: proposed plan's occupancy path, dashed, orange
    /world/plans/<vid>/approved       LineStrips2D: approved (ACK, green) or revised (PLAN, blue) path, solid
    /decisions                        TextLog: exactly one entry per audit record, level = ACK | PLAN | NACK
    /status/<vid>                     StateChange: cruising / awaiting_approval / executing / fallback
    /metrics/speed_kmh/<vid>          Scalars
    /metrics/min_distance_m, /metrics/d_safe_m, /metrics/arbitration_latency_ms   Scalars

Everything is logged with explicit times taken from the data; `log_time` is switched off, so the same
input gives the same content whether it arrives over Zenoh or is read back from the audit store.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import rerun as rr
import rerun.blueprint as rrb
from mindcavs_proto import VEHICLE_LENGTH_M, VEHICLE_WIDTH_M, AuditRecord, Observation, Plan, RunManifest, ScenarioSpec

from .geometry import min_pair_distance, plan_path, region_lines, road_lines, vehicle_outline

APPLICATION_ID = "mindcavs"
TIMELINE_STEP = "step"
TIMELINE_SIM_TIME = "sim_time"
DECISIONS = "decisions"
VEHICLES = "world/vehicles"
PLANS = "world/plans"
CAMERA = "world/camera"
STATUS = "status"
SPEED = "metrics/speed_kmh"
MIN_DISTANCE = "metrics/min_distance_m"
D_SAFE = "metrics/d_safe_m"
LATENCY = "metrics/arbitration_latency_ms"
FOLLOW_HALF_WIDTH_M = 45.0  # [m] the road view shows ±45 m around the vehicles' midpoint

STATUS_COLORS: dict[str, tuple[int, int, int]] = {
    "cruising": (79, 195, 247),  # light blue
    "awaiting_approval": (255, 179, 0),  # amber
    "executing": (102, 187, 106),  # green
    "fallback": (239, 83, 80),  # red
}
UNKNOWN_STATUS_COLOR = (189, 189, 189)
CRASHED_COLOR = (233, 30, 99)
KIND_COLORS: dict[str, tuple[int, int, int]] = {"ACK": (76, 175, 80), "PLAN": (33, 150, 243), "NACK": (244, 67, 54)}
PROPOSED_COLOR = (255, 152, 0, 200)
APPROVED_COLORS = {"ACK": (76, 175, 80, 110), "PLAN": (33, 150, 243, 110)}
SERIES_COLORS = [(0, 188, 212), (255, 87, 34), (156, 39, 176), (205, 220, 57), (121, 85, 72), (63, 81, 181)]
ROAD_COLOR = (230, 230, 230)
SEPARATOR_COLOR = (150, 150, 150)
LANE_LABEL_COLOR = (255, 241, 118)
EXIT_COLOR = (255, 213, 79)
REGION_COLOR = (171, 71, 188)  # MEC region boundaries and their overlap


class VehicleState(Protocol):
    """What a frame needs of a vehicle: a BSM or a telemetry entry."""

    vehicle_id: str
    x_m: float
    y_m: float
    speed_mps: float
    lane: int
    heading_rad: float


@dataclass(frozen=True)
class Proposal:
    """A proposed plan as the recorder needs it (from an IntentRequest, or from an audit record)."""

    vehicle_id: str
    request_id: str
    step: int
    sim_time_s: float
    plan: Plan
    observation: Observation


def blueprint(scenario: ScenarioSpec, time_panel: rrb.TimePanel | None = None) -> rrb.Blueprint:
    """Layout a recording opens with: the road (following the vehicles) on top, series, decisions and status below."""
    road = scenario.road
    top = -road.lane_width_m / 2 - 2.0
    lanes = road.lanes_count + (1 if road.exit else 0)
    bottom = (lanes - 0.5) * road.lane_width_m + 2.0
    road_view = rrb.Spatial2DView(
        name="Road (top-down, follows the vehicles)",
        origin=f"/{CAMERA}",
        contents=["/world/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=[-FOLLOW_HALF_WIDTH_M, FOLLOW_HALF_WIDTH_M], y_range=[top, bottom]),
        background=(38, 50, 56),
    )
    series = rrb.Vertical(
        rrb.TimeSeriesView(name="Speed (km/h)", origin=f"/{SPEED}"),
        rrb.TimeSeriesView(name="Minimum pairwise distance and d_safe (m)", origin="/metrics",
                           contents=[f"/{MIN_DISTANCE}", f"/{D_SAFE}"]),
        rrb.TimeSeriesView(name="Arbitration latency (ms, wall clock)", origin="/metrics", contents=[f"/{LATENCY}"]),
    )
    right = rrb.Vertical(
        rrb.Tabs(
            rrb.TextLogView(name="Decisions (ACK / PLAN / NACK)", origin=f"/{DECISIONS}"),
            rrb.TextDocumentView(name="Run", origin="/run"),
        ),
        rrb.StateTimelineView(name="Vehicle status", origin=f"/{STATUS}"),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Vertical(road_view, rrb.Horizontal(series, right, column_shares=[1, 1]), row_shares=[1, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        time_panel or rrb.TimePanel(state="expanded", timeline=TIMELINE_SIM_TIME),
    )


def open_recording(run_id: str, sinks: Iterable[Any], scenario: ScenarioSpec) -> rr.RecordingStream:
    """A new recording stream for one run, writing to `sinks` (rr.FileSink, rr.GrpcSink) with the default layout."""
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.set_log_time_enabled(False)  # only data time: sim_time and step
    rec.set_sinks(*sinks, default_blueprint=blueprint(scenario))
    rec.send_recording_name(run_id)
    return rec


def run_document(run_id: str, scenario: ScenarioSpec, mode: str, seed: int, manifest: RunManifest | None) -> str:
    """Markdown description of the run shown in the viewer's "Run" tab."""
    lines = [
        f"# {run_id}",
        "",
        f"**Scenario** {scenario.name}: {scenario.description}  ",
        f"**Mode** {mode} · **seed** {seed} · dt {scenario.dt_s} s · timeout {scenario.timeout_s} s  ",
        f"**Thresholds** d_safe {scenario.d_safe_m} m · d_conf {scenario.d_conf_m} m · δb {scenario.delta_b_kmh} km/h",
        "",
        "| vehicle | start lane | start x (m) | start speed (km/h) | goal | priority |",
        "|---|---|---|---|---|---|",
    ]
    for v in scenario.vehicles:
        goal = json.dumps(v.goal.model_dump(mode="json"), sort_keys=True)
        speed_kmh = v.speed_mps * 3.6
        lines.append(f"| {v.vehicle_id} | {v.lane} | {v.x_m:g} | {speed_kmh:.1f} | `{goal}` | {v.priority_class} |")
    road = scenario.road
    lines += ["", f"Road: {road.lanes_count} lanes, {road.lane_width_m} m wide, Lane 1 = leftmost (top of the view)."]
    if road.exit is not None:
        lines.append(f"Exit: Lane {road.exit_lane}, from x = {road.exit.start_x_m:g} m for {road.exit.length_m:g} m.")
    lines += [
        "",
        "Colours: vehicles by status — grey cruising, amber awaiting approval, green executing an approved plan,",
        "red fallback. Plans: dashed orange = proposed; solid green = approved as proposed (ACK); solid blue =",
        "revised by the MEC (PLAN). Bands are the predicted occupancy (vehicle width) over the plan's horizon.",
    ]
    if manifest is not None:
        lines += ["", f"Config hash `{manifest.config_hash}`", "", "| package | version |", "|---|---|"]
        lines += [f"| {name} | {version} |" for name, version in sorted(manifest.package_versions.items())]
    return "\n".join(lines) + "\n"


class RunRecorder:
    """Logs one run into a recording stream. Call from one thread only (rerun's time cursor is per thread).

    Plans stay visible until their horizon ends: their clearing is kept pending and logged when time passes
    it (`advance`), when the entity is replaced, or at `close` — at the same step in every case.
    """

    def __init__(
        self, rec: rr.RecordingStream, run_id: str, scenario: ScenarioSpec, *, mode: str, seed: int,
        manifest: RunManifest | None = None,
    ) -> None:
        self.rec = rec
        self.run_id = run_id
        self.scenario = scenario
        self.mode = mode
        self.seed = seed
        self.dt_s = scenario.dt_s
        self.decisions = 0
        self.frames = 0
        self.first_step: int | None = None
        self.last_step: int | None = None
        self._pending_clears: dict[str, int] = {}
        self._end_step: int | None = None
        self._last_event_step: int | None = None
        self._status: dict[str, str] = {}
        self._proposals: set[str] = set()
        self._series: set[str] = set()
        self._status_styled: set[str] = set()
        self._log_static(manifest)

    # --- static content ------------------------------------------------------------------------

    def _log_static(self, manifest: RunManifest | None) -> None:
        rec, road = self.rec, self.scenario.road
        lines = road_lines(road)
        rec.log("run", rr.TextDocument(run_document(self.run_id, self.scenario, self.mode, self.seed, manifest),
                                       media_type="text/markdown"), static=True)
        rec.log("world/road/edges", rr.LineStrips2D(lines.edges, radii=0.15, colors=ROAD_COLOR, draw_order=1.0),
                static=True)
        rec.log("world/road/separators", rr.LineStrips2D(lines.separators, radii=0.1, colors=SEPARATOR_COLOR,
                                                         draw_order=1.0), static=True)
        rec.log("world/road/lane_numbers", rr.Points2D(lines.label_positions, labels=lines.labels, radii=0.2,
                                                       colors=LANE_LABEL_COLOR, show_labels=True, draw_order=2.0),
                static=True)
        if lines.exit_lines:
            rec.log("world/road/exit", rr.LineStrips2D(lines.exit_lines, radii=0.15, colors=EXIT_COLOR,
                                                       draw_order=1.0), static=True)
            assert lines.exit_label_position is not None
            rec.log("world/road/exit_label", rr.Points2D([lines.exit_label_position], radii=0.3, colors=EXIT_COLOR,
                                                         labels=[f"Exit · Lane {road.exit_lane}"], show_labels=True),
                    static=True)
        if self.scenario.regions is not None:
            regions = region_lines(road, self.scenario.regions)
            rec.log("world/road/regions/boundaries", rr.LineStrips2D(regions.boundaries, radii=0.3,
                                                                     colors=REGION_COLOR, draw_order=1.5), static=True)
            rec.log("world/road/regions/overlap", rr.LineStrips2D(regions.overlap_edges, radii=0.08,
                                                                  colors=REGION_COLOR, draw_order=1.5), static=True)
            rec.log("world/road/regions/labels", rr.Points2D(regions.label_positions, labels=regions.labels,
                                                             radii=0.2, colors=REGION_COLOR, show_labels=True,
                                                             draw_order=2.0), static=True)
        rec.log(MIN_DISTANCE, rr.SeriesLines(names="min pairwise distance", colors=(0, 188, 212), widths=2.0),
                static=True)
        rec.log(D_SAFE, rr.SeriesLines(names=f"d_safe = {self.scenario.d_safe_m:g} m", colors=(244, 67, 54),
                                       widths=1.5), static=True)
        rec.log(LATENCY, rr.SeriesPoints(names="arbitration latency", colors=(255, 193, 7), markers="circle",
                                         marker_sizes=4.0), static=True)
        for index, v in enumerate(self.scenario.vehicles):
            self._series_style(v.vehicle_id, index)
            self._status_style(v.vehicle_id)
        rec.send_property("run", rr.AnyValues(run_id=self.run_id, scenario=self.scenario.name, mode=self.mode,
                                              seed=self.seed))

    def _series_style(self, vehicle_id: str, index: int | None = None) -> None:
        if vehicle_id in self._series:
            return
        self._series.add(vehicle_id)
        color = SERIES_COLORS[(len(self._series) - 1 if index is None else index) % len(SERIES_COLORS)]
        self.rec.log(f"{SPEED}/{vehicle_id}", rr.SeriesLines(names=vehicle_id, colors=color, widths=2.0), static=True)

    def _status_style(self, vehicle_id: str) -> None:
        if vehicle_id in self._status_styled:
            return
        self._status_styled.add(vehicle_id)
        self.rec.log(f"{STATUS}/{vehicle_id}", rr.StateConfiguration(
            values=list(STATUS_COLORS), labels=[s.replace("_", " ") for s in STATUS_COLORS],
            colors=list(STATUS_COLORS.values())), static=True)

    # --- time ---------------------------------------------------------------------------------

    def _at(self, step: int, sim_time_s: float | None = None) -> None:
        t = step * self.dt_s if sim_time_s is None else sim_time_s
        self.rec.set_time(TIMELINE_STEP, sequence=step)
        self.rec.set_time(TIMELINE_SIM_TIME, duration=t)

    def _show(self, path: str, archetype: Any, step: int, until_step: int | None) -> None:
        """Log `archetype` at `step`, replacing the entity's earlier content; clear it at `until_step`."""
        due = self._pending_clears.pop(path, None)
        if due is not None and due <= step:
            self._clear(path, due)
        self._at(step)
        self.rec.log(path, archetype)
        if until_step is not None:
            self._pending_clears[path] = until_step

    def _clear(self, path: str, step: int) -> None:
        self._at(step)
        self.rec.log(path, rr.Clear(recursive=False))

    def advance(self, step: int) -> None:
        """Time has reached `step`: log the clears that are due."""
        for path, due in sorted(self._pending_clears.items()):
            if due <= step:
                del self._pending_clears[path]
                self._clear(path, due)

    # --- content -------------------------------------------------------------------------------

    def frame(
        self, step: int, sim_time_s: float, vehicles: Iterable[VehicleState],
        statuses: Mapping[str, str | None] | None = None,
    ) -> None:
        """The world at `step`: vehicle boxes, speeds, minimum pairwise distance, d_safe, the view's camera."""
        vehicles = list(vehicles)
        statuses = statuses or {}
        self.advance(step)
        self._at(step, sim_time_s)
        self.frames += 1
        self._seen(step)
        self.first_step = step if self.first_step is None else min(self.first_step, step)
        self.last_step = step if self.last_step is None else max(self.last_step, step)
        for v in vehicles:
            status = statuses.get(v.vehicle_id)
            crashed = bool(getattr(v, "crashed", False))
            color = CRASHED_COLOR if crashed else STATUS_COLORS.get(status or "", UNKNOWN_STATUS_COLOR)
            label = f"{v.vehicle_id} · {v.speed_mps * 3.6:.1f} km/h · L{v.lane}"
            if status:
                label += f" · {status.replace('_', ' ')}"
            if crashed:
                label += " · CRASHED"
            width = getattr(v, "width_m", VEHICLE_WIDTH_M)
            outline = vehicle_outline(v.x_m, v.y_m, v.heading_rad, getattr(v, "length_m", VEHICLE_LENGTH_M), width)
            path = f"{VEHICLES}/{v.vehicle_id}"
            self.rec.log(path, rr.LineStrips2D([outline], radii=0.25, colors=color, labels=label, show_labels=False,
                                               draw_order=30.0))
            # The same text shown beside the box (a label drawn on the box would hide its outline and colour).
            self.rec.log(f"{path}/label", rr.Points2D([(v.x_m, v.y_m - width / 2 - 1.0)], radii=0.05, colors=color,
                                                      labels=label, show_labels=True, draw_order=31.0))
            self._series_style(v.vehicle_id)
            self.rec.log(f"{SPEED}/{v.vehicle_id}", rr.Scalars(v.speed_mps * 3.6))
        if vehicles:
            xs = [v.x_m for v in vehicles]
            self.rec.log(CAMERA, rr.Transform3D(translation=[(min(xs) + max(xs)) / 2, 0.0, 0.0]))
        distance = min_pair_distance([(v.x_m, v.y_m) for v in vehicles])
        if distance is not None:
            self.rec.log(MIN_DISTANCE, rr.Scalars(distance))
        self.rec.log(D_SAFE, rr.Scalars(self.scenario.d_safe_m))

    def status(self, vehicle_id: str, step: int, status: str) -> None:
        """A vehicle's status at `step` (from its Control); logged as a state change when it differs."""
        if self._status.get(vehicle_id) == status:
            return
        self._status[vehicle_id] = status
        self._status_style(vehicle_id)
        self._seen(step)
        self._at(step)
        self.rec.log(f"{STATUS}/{vehicle_id}", rr.StateChange(state=status))

    def proposal(self, proposal: Proposal) -> None:
        """A proposed plan: its predicted occupancy path, dashed, from the submission step to its horizon."""
        if proposal.request_id in self._proposals:
            return
        self._proposals.add(proposal.request_id)
        self._seen(proposal.step)
        obs = proposal.observation
        path = plan_path(
            proposal.plan, start_time_s=obs.sim_time_s, start_x_m=obs.x_m, start_lane=obs.lane,
            start_speed_mps=obs.speed_mps, road=self.scenario.road, dt_s=self.dt_s,
        )
        end_step = proposal.step + len(path.x_m) - 1
        self._show(
            f"{PLANS}/{proposal.vehicle_id}/proposed",
            rr.LineStrips2D(path.dashes(), radii=0.35, colors=PROPOSED_COLOR, draw_order=10.0,
                            labels=f"{proposal.vehicle_id} proposed ({proposal.request_id})", show_labels=False),
            proposal.step, end_step,
        )

    def decision(self, record: AuditRecord) -> None:
        """One audit record: exactly one decision log entry, the latency sample, and the approved path if any."""
        self.proposal(Proposal(record.vehicle_id, record.request_id, record.observation.step,
                               record.observation.sim_time_s, record.plan, record.observation))
        self.advance(record.step)
        self._seen(record.step)
        self._at(record.step, record.sim_time_s)
        self.decisions += 1
        delay_s = (record.effective_step - record.step) * self.dt_s
        text = (f"{record.kind} {record.vehicle_id}: {record.rationale} "
                f"[request {record.request_id}, effective at step {record.effective_step} (+{delay_s:.1f} s), "
                f"{record.reasoner}, {record.arbitration_latency_ms:.2f} ms"
                + (f", by {record.mec_id}" if self.scenario.regions is not None else "") + "]")
        if not record.verdict.ok and record.verdict.reasons:
            text += " validator: " + "; ".join(record.verdict.reasons)
        if record.verdict.conflicts_with:
            text += " conflicts with " + ", ".join(record.verdict.conflicts_with)
        self.rec.log(DECISIONS, rr.TextLog(text, level=record.kind, color=KIND_COLORS.get(record.kind)))
        self.rec.log(LATENCY, rr.Scalars(record.arbitration_latency_ms))
        proposed = f"{PLANS}/{record.vehicle_id}/proposed"
        approved = f"{PLANS}/{record.vehicle_id}/approved"
        if record.approved_plan is None:
            self._pending_clears.pop(proposed, None)
            self._clear(proposed, record.step)
            return
        obs = record.observation
        path = plan_path(
            record.approved_plan, start_time_s=obs.sim_time_s, start_x_m=obs.x_m, start_lane=obs.lane,
            start_speed_mps=obs.speed_mps, road=self.scenario.road, dt_s=self.dt_s,
            begin_time_s=record.effective_step * self.dt_s,
        )
        end_step = obs.step + len(path.x_m) - 1
        # Drawn from the decision step on: the part before it is history by the time the answer exists.
        skip = max(0, record.step - obs.step)
        points = path.points()[skip:] or path.points()[-1:]
        word = "approved (ACK)" if record.kind == "ACK" else "revised (PLAN)"
        self._show(
            approved,
            rr.LineStrips2D([points], radii=lane_width_band(self.scenario), colors=APPROVED_COLORS[record.kind],
                            draw_order=5.0, labels=f"{record.vehicle_id} {word}", show_labels=False),
            record.step, max(end_step, record.step + 1),
        )

    def _seen(self, step: int) -> None:
        self._last_event_step = step if self._last_event_step is None else max(self._last_event_step, step)

    def end(self, step: int) -> None:
        """The run's last step was reached (final tick): nothing of the run lies beyond it."""
        self._end_step = step
        self.advance(step)

    def close(self, flush_timeout_s: float | None = None) -> None:
        """Log every pending clear and flush the stream (file sinks are finalised by the caller's disconnect).

        Plans still shown end with the run: their clears are logged at the last step of the run (the final
        tick, or the last thing recorded), so the recording's time range stays the run's.
        `flush_timeout_s` bounds the wait for a viewer stream that may be gone; None waits for the file.
        """
        limit = self._end_step if self._end_step is not None else self._last_event_step
        for path, due in sorted(self._pending_clears.items()):
            self._clear(path, due if limit is None else min(due, limit))
        self._pending_clears.clear()
        if flush_timeout_s is None:
            self.rec.flush()
            return
        try:
            self.rec.flush(timeout_sec=flush_timeout_s)
        except Exception as exc:  # a viewer that went away must not lose the file: disconnect still writes it
            logging.getLogger(__name__).warning("run %s: flushing to the viewer failed: %s", self.run_id, exc)


def lane_width_band(scenario: ScenarioSpec) -> float:
    """Radius [m] of an approved path's band: half a vehicle's width, so the band is the occupied width."""
    return min(VEHICLE_WIDTH_M, scenario.road.lane_width_m) / 2


def observation_vehicles(observation: Observation) -> list[Any]:
    """The ego and its perceived neighbours as vehicle states (what export can draw without telemetry)."""
    return [observation, *observation.neighbours]


__all__ = [
    "APPLICATION_ID",
    "DECISIONS",
    "Proposal",
    "RunRecorder",
    "blueprint",
    "observation_vehicles",
    "open_recording",
]
