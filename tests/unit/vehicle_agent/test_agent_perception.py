"""Perception: ego state, neighbours within range, and the compact scene grid."""

from __future__ import annotations

import pytest
from vehicle_agent.domain.perception import observe


def test_observation_carries_ego_state(mk):
    bsms = mk.s1(step=7)
    obs = observe("V1", bsms, mk.road4, 7, 0.7)
    assert (obs.vehicle_id, obs.step, obs.sim_time_s) == ("V1", 7, 0.7)
    assert (obs.x_m, obs.y_m, obs.lane) == (56.0, 0.0, 1)
    assert obs.speed_mps == pytest.approx(40 / 3.6)
    assert [n.vehicle_id for n in obs.neighbours] == ["V2"]


def test_missing_ego_is_a_key_error(mk):
    with pytest.raises(KeyError):
        observe("V9", mk.s1(), mk.road4, 0, 0.0)


def test_neighbours_are_limited_to_sensor_range_and_sorted(mk):
    bsms = [
        mk.bsm("V1", 100.0, 1),
        mk.bsm("far", 201.0, 1),  # 101 m away
        mk.bsm("edge", 200.0, 1),  # exactly 100 m
        mk.bsm("B", 60.0, 3),
        mk.bsm("A", 130.0, 2),
    ]
    obs = observe("V1", bsms, mk.road4, 0, 0.0, sensor_range_m=100.0)
    assert [n.vehicle_id for n in obs.neighbours] == ["A", "B", "edge"]


def test_grid_has_one_row_per_lane_and_the_ego_in_the_centre(mk):
    obs = mk.obs("V1", mk.s1())
    rows = obs.scene.rows
    assert len(rows) == 4
    assert obs.scene.cell_length_m == 5.0
    assert all(len(r) == 21 for r in rows)  # 10 cells behind, the ego's, 10 ahead
    assert rows[0] == "." * 10 + "E" + "." * 10
    # V2 is 6 m behind in Lane 2: its body [-8.5, -3.5] m overlaps the cells centred at -10 m and -5 m
    assert rows[1] == "." * 8 + "xx" + "." * 11
    assert rows[2] == rows[3] == "." * 21


def test_grid_has_an_exit_row_when_the_road_has_an_exit(mk):
    bsms = [mk.bsm("V1", 420.0, 4), mk.bsm("X", 430.0, 5)]
    obs = mk.obs("V1", bsms, mk.road4_exit)
    assert len(obs.scene.rows) == 5
    assert obs.scene.rows[3][10] == "E"
    assert obs.scene.rows[4] == "." * 12 + "x" + "." * 8  # 10 m ahead: exactly the cell centred at +10 m


def test_vehicle_mid_lane_change_shows_in_both_lanes(mk):
    bsms = [mk.bsm("V1", 100.0, 1), mk.bsm("C", 120.0, 2, y_m=2.5)]  # reported in Lane 2, body over the line
    rows = mk.obs("V1", bsms).scene.rows
    assert rows[0][14] == "x" and rows[1][14] == "x"
    assert rows[2][14] == "."


def test_vehicles_outside_the_grid_are_not_drawn_but_still_perceived(mk):
    bsms = [mk.bsm("V1", 100.0, 1), mk.bsm("F", 180.0, 1)]  # 80 m ahead: in range, beyond the 50 m grid
    obs = mk.obs("V1", bsms)
    assert "x" not in "".join(obs.scene.rows)
    assert [n.vehicle_id for n in obs.neighbours] == ["F"]


def test_an_observation_without_scene_filters_exactly_as_one_with_it():
    # the training loop's filter-only observations leave the grid out: the filter must not read it
    from dataclasses import replace

    from sim_conductor.domain.world import World
    from vehicle_agent.domain.perception import NO_SCENE
    from vehicle_agent.domain.safety_filter import FilterParams, SafetyFilter

    from mindcavs.traffic import TrafficParams, generate

    spec = generate(TrafficParams(vehicles=16, connected_share=1.0, seed=11))
    world = World(spec, seed=0)
    ids = [v.vehicle_id for v in spec.vehicles]
    with_grid = {v: SafetyFilter(spec.road, FilterParams(dt_s=spec.dt_s)) for v in ids}
    without = {v: SafetyFilter(spec.road, FilterParams(dt_s=spec.dt_s)) for v in ids}
    reduced = solved = 0
    for k in range(120):
        bsms = world.bsms()
        for i, vid in enumerate(ids):
            # lane changes and hard acceleration onto leaders: the gate, the side cap and the QP all act
            lane, speed = 1 + (i + k // 30) % spec.road.lanes_count, 30.0
            full = observe(vid, bsms, spec.road, world.step, world.sim_time_s)
            bare = observe(vid, bsms, spec.road, world.step, world.sim_time_s, with_scene=False)
            assert bare.scene == NO_SCENE and bare.model_copy(update={"scene": full.scene}) == full
            got = with_grid[vid].filter(full, lane, speed)
            other = without[vid].filter(bare, lane, speed)
            # everything but the solver's wall-clock time
            assert other[:2] == got[:2] and replace(other[2], solve_time_s=0.0) == replace(got[2], solve_time_s=0.0)
            reduced += got[2].speed_reduced or got[2].lane_held
            solved += got[2].active
            world.apply_control(vid, got[0], got[1])
        world.advance()
    assert reduced > 0 and solved > 0
