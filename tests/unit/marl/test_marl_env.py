"""MarlHighwayEnv: PettingZoo API compliance, seeding, the action mapping on the World and the reward's signs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from mindcavs_proto import ScenarioSpec, load_scenario
from pettingzoo.test import parallel_api_test
from vehicle_agent.marl_policy import ACTIONS, OBS_SIZE, ManeuverController

from mindcavs.marl.env import MarlHighwayEnv, RandomizationParams, RewardParams, sample_episode

KEEP, LEFT, RIGHT, FASTER, SLOWER = (ACTIONS.index(a) for a in ("keep", "left", "right", "faster", "slower"))


def _two_vehicles(v1_lane: int, v1_x_m: float, v2_lane: int, v2_x_m: float) -> ScenarioSpec:
    """V1 must reach Lane 4, V2 keeps its lane, both at 40 km/h."""
    base = load_scenario("S1").model_dump()
    base["name"] = "T"
    base["vehicles"] = [
        {"vehicle_id": "V1", "lane": v1_lane, "x_m": v1_x_m, "speed_mps": 11.1111, "goal": "move to lane 4"},
        {"vehicle_id": "V2", "lane": v2_lane, "x_m": v2_x_m, "speed_mps": 11.1111, "goal": "keep lane"},
    ]
    return ScenarioSpec.model_validate(base)


def test_parallel_api_test_passes_without_warnings():
    env = MarlHighwayEnv(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=1000)
    assert [str(w.message) for w in caught] == []


def test_agents_are_the_scenario_vehicles_and_spaces_fit():
    env = MarlHighwayEnv(seed=0)
    obs, infos = env.reset(seed=1)
    assert env.possible_agents == ["V1", "V2"]
    assert set(obs) == set(infos) == {"V1", "V2"}
    for a, x in obs.items():
        assert x.shape == (OBS_SIZE,)
        assert env.observation_space(a).contains(x)
        assert env.action_space(a).n == len(ACTIONS)


def test_reset_is_seeded_and_randomises_episodes():
    a, b = MarlHighwayEnv(seed=0), MarlHighwayEnv(seed=0)
    specs_a = [a.reset(seed=5)[0]["V1"]] + [a.reset()[0]["V1"] for _ in range(5)]
    specs_b = [b.reset(seed=5)[0]["V1"]] + [b.reset()[0]["V1"] for _ in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(specs_a, specs_b, strict=True))
    assert len({x.tobytes() for x in specs_a}) > 1  # the episodes differ from each other


def test_sampled_episodes_keep_ids_road_and_spacing():
    base = load_scenario("S3")
    rng = np.random.default_rng(0)
    params = RandomizationParams()
    goals = set()
    for _ in range(200):
        spec = sample_episode(base, rng, params)
        assert [v.vehicle_id for v in spec.vehicles] == ["V1", "V2"]
        assert spec.road == base.road and spec.timeout_s == base.timeout_s
        assert spec.target_vehicle_ids  # at least one vehicle has a lane or exit goal
        v1, v2 = spec.vehicles
        assert np.hypot(v1.x_m - v2.x_m, (v1.lane - v2.lane) * 4.0) >= params.min_distance_m - 1.1
        goals |= {v.goal.kind for v in spec.vehicles}
    assert goals == {"keep_lane", "reach_lane", "take_exit"}


def test_exact_reset_plays_the_scenario_as_written():
    env = MarlHighwayEnv(seed=0)
    env.reset(options={"scenario": "S2", "randomize": False})
    assert env.episode_scenario == load_scenario("S2")


@pytest.mark.parametrize("action", range(len(ACTIONS)))
def test_env_applies_actions_exactly_as_the_runtime_controller(action):
    env = MarlHighwayEnv(["S1"], randomize=False, seed=0)
    env.reset()
    bsm = next(b for b in env.world.bsms() if b.vehicle_id == "V1")
    spec = env.episode_scenario.vehicle("V1")
    expected = ManeuverController(env._state["V1"].target, spec.lane, spec.speed_mps, env.episode_scenario.road)
    lane, speed = expected.apply(action, bsm, 0.0)
    env.step({"V1": action, "V2": KEEP})
    assert env.world.target_lane_of("V1") == lane
    assert env._state["V1"].controller.target_speed_mps == pytest.approx(speed)


def test_progress_toward_the_goal_is_rewarded_and_moving_away_is_not():
    spec = _two_vehicles(2, 150.0, 1, 50.0)
    env = MarlHighwayEnv([spec], randomize=False, seed=0)
    env.reset()
    _, toward, *_ = env.step({"V1": RIGHT, "V2": KEEP})
    env.reset()
    _, away, *_ = env.step({"V1": LEFT, "V2": KEEP})
    env.reset()
    _, idle, *_ = env.step({"V1": KEEP, "V2": KEEP})
    assert toward["V1"] > 0
    assert away["V1"] < 0
    assert idle["V1"] == pytest.approx(-env.reward_params.time_cost, abs=1e-6)


def test_goal_bonus_and_termination():
    spec = _two_vehicles(3, 150.0, 1, 50.0)
    env = MarlHighwayEnv([spec], randomize=False, seed=0)
    env.reset()
    rewards, terminated = {}, {}
    for _ in range(6):
        _, rewards, terminated, _, infos = env.step({a: RIGHT if a == "V1" else KEEP for a in env.agents})
        if terminated.get("V1"):
            break
    assert terminated["V1"] and infos["V1"]["reached"]
    assert rewards["V1"] > env.reward_params.goal_bonus * 0.9
    assert env.agents == []  # the only lane goal is done: the episode is over


def test_gap_violations_are_penalised():
    far = _two_vehicles(1, 100.0, 2, 50.0)
    close = _two_vehicles(1, 50.0, 2, 50.0)
    rewards = {}
    for name, spec in (("far", far), ("close", close)):  # side by side, 4 m apart: below d_safe = 5 m every frame
        env = MarlHighwayEnv([spec], randomize=False, seed=0)
        env.reset()
        _, r, *_ = env.step({"V1": KEEP, "V2": KEEP})
        rewards[name] = r
    assert rewards["close"]["V1"] < 0 and rewards["close"]["V2"] < 0
    assert rewards["close"]["V1"] <= rewards["far"]["V1"] - 5 * RewardParams().gap_violation + 1e-6
    assert rewards["far"]["V2"] == pytest.approx(0.0, abs=1e-6)


def test_braking_is_penalised():
    spec = _two_vehicles(1, 150.0, 2, 50.0)
    env = MarlHighwayEnv([spec], randomize=False, seed=0)
    env.reset()
    _, keep, *_ = env.step({"V1": KEEP, "V2": KEEP})
    env.reset()
    _, slower, *_ = env.step({"V1": SLOWER, "V2": KEEP})
    assert slower["V1"] < keep["V1"] < 0


def test_traffic_episodes_are_generated_highways_whose_connected_vehicles_are_the_agents():
    from mindcavs.marl.env import RandomizationParams

    params = RandomizationParams(traffic_fraction=1.0, traffic_vehicles=(8,), traffic_connected_shares=(0.5,))
    env = MarlHighwayEnv(randomization=params, seed=5)
    assert env.possible_agents[:2] == ["V1", "V2"] and len(env.possible_agents) == 8
    obs, _ = env.reset()
    spec = env.episode_scenario
    assert spec.name.startswith("traffic_n8_c50_") and int(spec.name.rsplit("_s", 1)[1]) >= params.traffic_seed_base
    connected = [v.vehicle_id for v in spec.vehicles if v.connected]
    assert len(connected) == 4 and env.agents == connected and sorted(obs) == sorted(connected)
    background = [v.vehicle_id for v in spec.vehicles if not v.connected]
    assert len(background) == 4
    assert all(b not in env.possible_agents for b in background)  # highway-env drives them: no agent, no action
    xs = {b.vehicle_id: b.x_m for b in env.world.bsms()}
    _, rewards, *_ = env.step(dict.fromkeys(env.agents, 0))
    assert sorted(rewards) == sorted(connected)
    moved = {b.vehicle_id: b.x_m - xs[b.vehicle_id] for b in env.world.bsms()}
    assert all(moved[b] > 1.0 for b in background)  # stepped by their IDM over the decision's 0.5 s
    # the scenario's own episodes still come when asked for by name
    obs, _ = env.reset(options={"scenario": "S1", "randomize": False})
    assert env.episode_scenario.name == "S1" and env.agents == ["V1", "V2"]


def test_with_the_safety_filter_the_node_s_lane_change_gate_holds_a_merge_the_world_alone_would_make():
    """S1: V1 starts 6 m ahead of V2, one lane over. Asked to merge at once, the world lets it; the node's gate does
    not (too close ahead of a follower in the new lane), and the policy must learn what the stack allows."""
    from vehicle_agent.public import ACTIONS

    right = ACTIONS.index("right")
    ys = {}
    for with_filter in (False, True):
        env = MarlHighwayEnv(safety_filter=with_filter, seed=0)
        env.reset(options={"scenario": "S1", "randomize": False})
        y0 = next(b.y_m for b in env.world.bsms() if b.vehicle_id == "V1")
        env.step({"V1": right, "V2": 0})
        ys[with_filter] = next(b.y_m for b in env.world.bsms() if b.vehicle_id == "V1") - y0
    assert ys[False] > 0.5  # drifting into Lane 2 within the decision's 0.5 s
    assert abs(ys[True]) < 0.05  # held in Lane 1
