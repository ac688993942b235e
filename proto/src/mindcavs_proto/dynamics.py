"""Vehicle dynamics constants shared by the world, the vehicle agents and the arbiter's occupancy model."""

from __future__ import annotations

VEHICLE_LENGTH_M = 5.0  # [m] highway-env's default vehicle length
VEHICLE_WIDTH_M = 2.0  # [m]
# [m] bound on a control's lateral offset from its lane's centre: a 2 m body inside a 4 m lane (the world clips
# it further on narrower lanes)
MAX_LATERAL_OFFSET_M = 1.0
MAX_ACCEL_MPS2 = 6.0  # [m/s²] bound on |acceleration| enforced by the conductor's world, in every mode
# [s] time a lane change occupies both lanes. Measured in the world: the reported lane
# switches 0.4 s after the command and the offset to the new centre is < 0.2 m after 1.8 s at
# 40-50 km/h; 2.5 s covers that with margin and is what plans hold per lane and occupancy assumes.
LANE_CHANGE_S = 2.5
SPEED_TAU_S = 0.6  # [s] the world's speed controller: a = (v_target - v) / SPEED_TAU_S, then bounded
SUBSTEPS_PER_STEP = 2  # physics sub-steps per 0.1 s simulation step in the world
# [m²/s] a lane change costs about this / speed of forward progress against a straight path (measured)
LANE_CHANGE_X_LOSS_M2PS = 7.7
# [m] ... and never more than this: below ~4 m/s the world's heading limit takes over (2.07 m at 1 m/s, measured)
LANE_CHANGE_X_LOSS_MAX_M = 2.0
LANE_CHANGE_X_LOSS_LANE_WIDTH_M = 4.0  # [m] the lane width those two were measured on (the loss scales with width²)


def lane_change_x_loss_scale_m2ps(lane_width_m: float) -> float:
    """[m²/s] speed times the forward progress a one-lane change costs, on lanes `lane_width_m` wide (uncapped)."""
    return LANE_CHANGE_X_LOSS_M2PS * (lane_width_m / LANE_CHANGE_X_LOSS_LANE_WIDTH_M) ** 2


def lane_change_x_loss_m(speed_mps: float, lane_width_m: float, lanes_crossed: int = 1) -> float:
    """[m] how far behind a straight-driving vehicle a lane change leaves one starting at `speed_mps`."""
    loss = lane_change_x_loss_scale_m2ps(lane_width_m) * lanes_crossed / max(speed_mps, 1.0)
    return min(loss, LANE_CHANGE_X_LOSS_MAX_M)
