"""The simulated world: a highway-env road built from a scenario, stepped directly and read out as BSMs/telemetry."""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from mindcavs_proto import BSM, MAX_ACCEL_MPS2, ScenarioSpec, TelemetryFrame, VehicleTelemetry

from .indexed_road import IndexedRoad, IndexedRoadNetwork

MAX_ACCELERATION_MPS2 = MAX_ACCEL_MPS2  # shared bound (mindcavs_proto.dynamics); highway-env itself does not clip
MAX_TARGET_SPEED_MPS = 40.0  # [m/s] highway-env's Vehicle.MAX_SPEED; the speed limit is the arbiter's business
SUBSTEPS_PER_STEP = 2  # physics and low-level controllers run at 20 Hz under the 10 Hz lockstep

# Measured with this controller (SUBSTEPS_PER_STEP = 2, dt = 0.1 s) for one 4 m lane change at 40 km/h, counted from
# the control that names the new lane (applied before the step's advance) to the first frame showing the effect:
# the reported lane switches after 0.4 s, |lateral offset to the new lane centre| < 0.2 m after 1.8 s (< 0.05 m
# after 2.7 s); no overshoot, peak heading ~22 deg, peak lateral speed ~5.5 m/s. At 50 km/h: 0.5 s / 1.7 s.
# A two-lane jump (lane 2 -> 4 at once) reports the far lane after 1.0 s and settles after 2.4 s (heading ~41 deg).
# The arbiter sizes its occupancy intervals with these (the vehicle overlaps both lanes for most of the settle time).
LANE_CHANGE_LANE_SWITCH_S = 0.4  # [s] target change -> reported lane is the new one (40 km/h, one lane)
LANE_CHANGE_SETTLE_S = 1.8  # [s] target change -> |lateral offset to new lane centre| < 0.2 m (40 km/h, one lane)

_POSITION_DECIMALS = 4  # x, y, speed: 0.1 mm / 0.1 mm/s keeps JSON short and stable
_HEADING_DECIMALS = 5

# Road-network node names: main segments s0 -> s1 (-> s2 -> s3) along +x, and the exit continuation s2 -> exit.
_EXIT_NODE = "exit"


class ConductedVehicle(ControlledVehicle):
    """highway-env's two-loop controlled vehicle with acceleration bounded to ±MAX_ACCELERATION_MPS2, steering to
    its target lane's centre line or to a line `lateral_offset_m` beside it (+ toward the next lane's number)."""

    lateral_offset_m: float = 0.0

    def clip_actions(self) -> None:
        """Clip as highway-env does, then bound acceleration (also the crash braking, which would exceed it)."""
        super().clip_actions()
        # np.clip's value on a float (NaN and -0.0 included), without its dispatch: this runs every substep
        self.action["acceleration"] = float(
            min(max(self.action["acceleration"], -MAX_ACCELERATION_MPS2), MAX_ACCELERATION_MPS2)
        )

    def act(self, action: dict | str | None = None) -> None:
        """highway-env's `ControlledVehicle.act` for the world's call (no high-level action), with its scalar
        `np.clip` of the steering as min/max (same value; `clip_actions` makes it a float either way)."""
        if action is not None:
            super().act(action)
            return
        self.follow_road()
        steering = _clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                         self.MAX_STEERING_ANGLE)
        Vehicle.act(self, {"steering": steering, "acceleration": self.speed_control(self.target_speed)})

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """highway-env's `ControlledVehicle.steering_control`, step for step, with its scalar `np.clip`s as
        min/max: the same float in every case (NaN and -0.0 included) without numpy's dispatch, which was a
        sixth of the conductor's time at 100 vehicles. The trigonometry stays numpy's, so every value is the
        library's to the last bit (a test compares the two on random states and whole runs)."""
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        # an offset of 0 leaves highway-env's arithmetic untouched (x - 0.0 would be the same float, but the branch
        # says so): a run that never offsets is the library's bit for bit
        lateral_error_m = lane_coords[1] - self.lateral_offset_m if self.lateral_offset_m else lane_coords[1]
        lateral_speed_command = -self.KP_LATERAL * lateral_error_m
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = _clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)


def _clip(value: float, low: float, high: float) -> float:
    # np.clip's result on one number: NaN stays NaN (max/min return their first argument when it compares false)
    return min(max(value, low), high)


def _round(value: float, decimals: int) -> float:
    # + 0.0 turns -0.0 into 0.0 so that JSON never shows "-0.0"
    return round(float(value), decimals) + 0.0


class World:
    """A straight highway (with an optional exit lane on the right) and the scenario's vehicles, stepped by dt.

    Lanes are in the paper's numbering everywhere in this API: 1 = leftmost (highway-env lane index 0, y = 0),
    `lanes_count + 1` = the auxiliary exit lane where the road has one.

    Connected vehicles follow the controls applied to them. Vehicles marked `connected = false` are background
    traffic: highway-env's own `IDMVehicle` (IDM car following, MOBIL lane changes) with the scenario speed as
    its desired speed; they take no controls. The world is built from `scenario.realised(seed)`, so a
    `[jitter]` table gives each seed its own initial states.
    """

    def __init__(self, scenario: ScenarioSpec, seed: int = 0) -> None:
        scenario = scenario.realised(seed)
        self._scenario = scenario
        self._seed = seed
        self._dt_s = scenario.dt_s
        self._step = 0
        self._exit_lanes: set[LaneIndex] = set()
        self._network = self._build_network()
        # highway-env's dynamics are deterministic; this generator (the run seed) feeds its only random choices:
        # route choices at a fork, for connected and background vehicles alike. IndexedRoad: highway-env's road
        # with the same neighbours and collisions, found without scanning every vehicle (it scales with the fleet)
        self._road = IndexedRoad(network=self._network, np_random=np.random.RandomState(seed), record_history=False)
        self._vehicles: dict[str, ControlledVehicle] = {}
        self._background: set[str] = set()
        # turn signals of this step's controls, and those the BSMs show (the last step's: off without a control)
        self._signals: dict[str, int] = {}
        self._shown_signals: dict[str, int] = {}
        width_m = scenario.road.lane_width_m
        for spec in scenario.vehicles:
            position = np.array([spec.x_m, (spec.lane - 1) * width_m], dtype=np.float64)
            vehicle: ControlledVehicle
            if spec.connected:
                vehicle = ConductedVehicle(self._road, position, heading=0.0, speed=spec.speed_mps)
            else:
                # highway-env's defaults throughout; its MOBIL decision timer starts from the position (no draw)
                vehicle = IDMVehicle(self._road, position, heading=0.0, speed=spec.speed_mps)
                self._background.add(spec.vehicle_id)
            # ControlledVehicle treats target_speed=0 as "use current speed"; set it explicitly
            vehicle.target_speed = spec.speed_mps
            self._road.vehicles.append(vehicle)
            self._vehicles[spec.vehicle_id] = vehicle

    def _build_network(self) -> RoadNetwork:
        """Segments along +x; where the exit runs, the segment has one more lane, then the exit continues alone.

        Every segment holds all highway lanes, so lane changes among them work everywhere; highway-env's
        `next_lane` keeps a vehicle's lane index across segment ends and keeps an exit-lane vehicle on the exit.
        """
        road = self._scenario.road
        n = road.lanes_count
        segments: list[tuple[float, float, bool]] = [(0.0, road.length_m, False)]  # (x0, x1, has exit lane)
        exit_end_m = road.length_m
        if road.exit is not None and road.exit.start_x_m < road.length_m:
            exit_end_m = min(road.exit.start_x_m + road.exit.length_m, road.length_m)
            segments = [(0.0, road.exit.start_x_m, False), (road.exit.start_x_m, exit_end_m, True)]
            if exit_end_m < road.length_m:
                segments.append((exit_end_m, road.length_m, False))
        net = IndexedRoadNetwork()
        for k, (x0_m, x1_m, has_exit) in enumerate(segments):
            nodes = (f"s{k}", f"s{k + 1}")
            lanes = n + 1 if has_exit else n
            for i in range(lanes):
                line_types = (
                    LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
                    LineType.CONTINUOUS_LINE if i == lanes - 1 else LineType.NONE,
                )
                net.add_lane(*nodes, self._straight_lane(x0_m, x1_m, i, line_types))
            if has_exit:
                self._exit_lanes.add((*nodes, n))
                if exit_end_m < road.length_m:
                    # Past its end the auxiliary lane simply runs on straight, as its own one-lane road
                    lane = self._straight_lane(exit_end_m, road.length_m, n, (LineType.CONTINUOUS_LINE,) * 2)
                    net.add_lane(nodes[1], _EXIT_NODE, lane)
                    self._exit_lanes.add((nodes[1], _EXIT_NODE, 0))
        return net

    def _straight_lane(self, x0_m: float, x1_m: float, index: int, line_types: tuple[int, int]) -> StraightLane:
        road = self._scenario.road
        y_m = index * road.lane_width_m
        return StraightLane(
            [x0_m, y_m],
            [x1_m, y_m],
            width=road.lane_width_m,
            line_types=line_types,
            speed_limit=road.speed_limit_mps,
        )

    # --- read-only state ------------------------------------------------------------------------------------------

    @property
    def scenario(self) -> ScenarioSpec:
        """The scenario this world was built from."""
        return self._scenario

    @property
    def seed(self) -> int:
        """The run seed the world was built with."""
        return self._seed

    @property
    def dt_s(self) -> float:
        """Length of one lockstep step [s]."""
        return self._dt_s

    @property
    def step(self) -> int:
        """Number of steps advanced so far (0 at the start)."""
        return self._step

    @property
    def sim_time_s(self) -> float:
        """Simulation time of the current step [s], rounded so it does not drift (step * dt)."""
        return round(self._step * self._dt_s, 6)

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        """Vehicle ids in scenario order."""
        return tuple(self._vehicles)

    @property
    def road(self) -> Road:
        """The underlying highway-env road (for renderers and diagnostics; do not step it yourself)."""
        return self._road

    def lane_of(self, vehicle_id: str) -> int:
        """Paper-numbered lane a vehicle is reported in; KeyError for an unknown id."""
        return self._paper_lane(self._vehicles[vehicle_id].lane_index)

    def target_lane_of(self, vehicle_id: str) -> int:
        """Paper-numbered lane a vehicle is currently steering to; KeyError for an unknown id."""
        return self._paper_lane(self._vehicles[vehicle_id].target_lane_index)

    def _paper_lane(self, lane_index: LaneIndex) -> int:
        if lane_index in self._exit_lanes:
            return self._scenario.road.lanes_count + 1
        return int(lane_index[2]) + 1

    # --- commands -------------------------------------------------------------------------------------------------

    def apply_control(self, vehicle_id: str, target_lane: int, target_speed_mps: float, turn_signal: int = 0,
                      lateral_offset_m: float = 0.0) -> None:
        """Set a vehicle's lane and speed targets; the low-level controllers track them from the next advance().

        `turn_signal` (-1, 0, +1) shows in the vehicle's BSMs after that advance (off for a vehicle that sent none).
        `lateral_offset_m` moves the line the steering follows beside the target lane's centre (+ toward lane + 1),
        clipped so that the body stays inside the lane.

        `target_lane` is paper-numbered and clipped to the lanes of the road segment the vehicle is on (the exit
        lane exists only where the exit runs); the speed is clipped to [0, MAX_TARGET_SPEED_MPS].
        Raises KeyError for an unknown vehicle id, ValueError for a background vehicle (it takes no controls).
        """
        vehicle = self._vehicles[vehicle_id]
        if vehicle_id in self._background:
            raise ValueError(f"vehicle {vehicle_id} is background traffic (connected = false): it takes no controls")
        # The target lane's segment is the one highway-env's follow_road keeps current ahead of the vehicle
        _from, _to, _ = vehicle.target_lane_index
        lanes_here = len(self._network.graph[_from][_to])
        index = int(np.clip(int(target_lane) - 1, 0, lanes_here - 1))
        vehicle.target_lane_index = (_from, _to, index)
        vehicle.target_speed = float(np.clip(target_speed_mps, 0.0, MAX_TARGET_SPEED_MPS))
        if isinstance(vehicle, ConductedVehicle):
            room_m = max(0.0, (self._scenario.road.lane_width_m - float(vehicle.WIDTH)) / 2)
            vehicle.lateral_offset_m = _clip(float(lateral_offset_m), -room_m, room_m) + 0.0
        if turn_signal:
            self._signals[vehicle_id] = 1 if turn_signal > 0 else -1
        else:
            self._signals.pop(vehicle_id, None)

    def advance(self) -> None:
        """Step the world by dt: SUBSTEPS_PER_STEP rounds of low-level control and physics, targets held fixed."""
        sub_dt_s = self._dt_s / SUBSTEPS_PER_STEP
        for _ in range(SUBSTEPS_PER_STEP):
            self._road.act()
            self._road.step(sub_dt_s)
        self._step += 1
        self._shown_signals, self._signals = self._signals, {}

    # --- read-out -------------------------------------------------------------------------------------------------

    @property
    def background_vehicle_ids(self) -> tuple[str, ...]:
        """Ids of the background (non-connected) vehicles, in scenario order."""
        return tuple(vid for vid in self._vehicles if vid in self._background)

    def bsms(self) -> tuple[BSM, ...]:
        """Every vehicle's Basic Safety Message for the current step, in scenario order."""
        step, t_s = self._step, self.sim_time_s
        signals = self._shown_signals
        return tuple(
            BSM(
                vehicle_id=vid,
                step=step,
                sim_time_s=t_s,
                x_m=_round(v.position[0], _POSITION_DECIMALS),
                y_m=_round(v.position[1], _POSITION_DECIMALS),
                speed_mps=_round(v.speed, _POSITION_DECIMALS),
                heading_rad=_round(utils.wrap_to_pi(v.heading), _HEADING_DECIMALS),
                lane=self._paper_lane(v.lane_index),
                length_m=float(v.LENGTH),
                width_m=float(v.WIDTH),
                crashed=bool(v.crashed),
                connected=vid not in self._background,
                turn_signal=signals.get(vid, 0),
            )
            for vid, v in self._vehicles.items()
        )

    def frame(self) -> TelemetryFrame:
        """The telemetry frame of the current step (same rounding as the BSMs)."""
        return frame_from_bsms(self._step, self.sim_time_s, self.bsms())


def frame_from_bsms(step: int, sim_time_s: float, bsms: tuple[BSM, ...]) -> TelemetryFrame:
    """A telemetry frame holding the run contract's fields of the given BSMs."""
    return TelemetryFrame(
        step=step,
        sim_time_s=sim_time_s,
        vehicles=tuple(
            VehicleTelemetry(
                vehicle_id=b.vehicle_id,
                x_m=b.x_m,
                y_m=b.y_m,
                speed_mps=b.speed_mps,
                lane=b.lane,
                heading_rad=b.heading_rad,
                connected=b.connected,
                crashed=b.crashed,
            )
            for b in bsms
        ),
    )
