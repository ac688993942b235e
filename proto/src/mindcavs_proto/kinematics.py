"""Kinematic messages: the Basic Safety Message and the vehicle's local observation."""

from __future__ import annotations

from pydantic import Field

from .base import SCHEMA_VERSION, WireModel


class BSM(WireModel):
    """Basic Safety Message: one vehicle's kinematic state at a simulation step (SAE J2735 in spirit)."""

    schema_version: int = SCHEMA_VERSION
    vehicle_id: str
    step: int = Field(ge=0)
    sim_time_s: float = Field(ge=0)
    x_m: float
    y_m: float
    speed_mps: float
    heading_rad: float
    lane: int = Field(ge=1, description="Paper numbering: 1 = leftmost; lanes_count + 1 = exit ramp")
    length_m: float = 5.0
    width_m: float = 2.0
    crashed: bool = False
    # Omitted while true, so the BSMs (and the audit records quoting them) of connected vehicles keep their bytes.
    connected: bool = Field(
        default=True, exclude_if=lambda value: value is True,
        description="False: background traffic (highway-env IDM/MOBIL), which has no agent and sends no intents",
    )
    # J2735's exteriorLights / ETSI CAM's turn signals: +1 toward a higher lane number, -1 toward a lower one.
    # Omitted while off, so BSMs of vehicles that never signal keep their bytes.
    turn_signal: int = Field(
        default=0, ge=-1, le=1, strict=True, exclude_if=lambda value: value == 0,
        description="The vehicle's turn signal: +1 toward lane + 1, -1 toward lane - 1, 0 off",
    )


class SceneGrid(WireModel):
    """Compact top-down occupancy around the ego vehicle: one string per lane (row 0 = Lane 1).

    Each character is one longitudinal cell of `cell_length_m`, from `-behind_m` to `+ahead_m`
    relative to the ego; '.' free, 'x' occupied by another vehicle, 'E' the ego vehicle.
    """

    cell_length_m: float = Field(gt=0)
    behind_m: float = Field(ge=0)
    ahead_m: float = Field(ge=0)
    rows: tuple[str, ...]


class Observation(WireModel):
    """Local observation o = (pose, velocity, lane, compact scene) of the paper's §III."""

    schema_version: int = SCHEMA_VERSION
    vehicle_id: str
    step: int = Field(ge=0)
    sim_time_s: float = Field(ge=0)
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    lane: int = Field(ge=1)
    scene: SceneGrid
    neighbours: tuple[BSM, ...] = Field(default=(), description="Other vehicles as perceived locally")
