"""DQN trainer smoke runs: a few hundred steps change the weights, and the same seed gives identical weights."""

from __future__ import annotations

import json

import torch
from mindcavs_proto import load_scenario
from vehicle_agent.marl_policy import build_network, load_network, sidecar_path

from mindcavs.marl.dqn import DQNConfig, save, train
from mindcavs.marl.env import RandomizationParams
from mindcavs.marl.evaluate import EvalSettings, run_scenario

# S1-S3 variants only and no filter: a quick run (the shipped recipe's traffic and filter are tested in test_marl_env)
SMOKE = DQNConfig(seed=7, env_steps=200, learning_starts=40, batch_size=32, buffer_size=2_000, target_update=50,
                  hidden_sizes=(32, 32), eval_every=0, safety_filter=False, randomization=RandomizationParams())


def _state(result) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in result.net.state_dict().items()}


def test_training_changes_the_weights_and_is_deterministic_per_seed(tmp_path):
    first = train(SMOKE)
    second = train(SMOKE)
    other = train(DQNConfig(**{**SMOKE.__dict__, "seed": 8}))
    torch.manual_seed(SMOKE.seed)
    initial = build_network(SMOKE.hidden_sizes).state_dict()
    a, b, c = _state(first), _state(second), _state(other)
    assert any(not torch.equal(a[k], initial[k]) for k in a)  # learning happened
    assert all(torch.equal(a[k], b[k]) for k in a)  # same seed, identical weights
    assert any(not torch.equal(a[k], c[k]) for k in a)  # another seed, other weights
    assert first.transitions > SMOKE.env_steps and first.episodes > 0

    weights = save(first, tmp_path)
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    meta = json.loads(sidecar_path(weights).read_text())
    assert meta["training"]["seed"] == 7 and meta["training"]["env_steps"] == 200
    # every option spelled out: the command's defaults are the shipped recipe (traffic and the filter on)
    assert meta["training"]["command"] == ("mindcavs train-marl --seed 7 --env-steps 200 --traffic-fraction 0 "
                                           "--no-safety-filter")
    net, _ = load_network(weights)
    assert all(torch.equal(net.state_dict()[k], a[k]) for k in a)


def test_shipped_weights_reach_the_s1_goal():
    net, _ = load_network()
    metrics = run_scenario(load_scenario("S1"), 0, net, EvalSettings())
    assert metrics.completed and metrics.gap_violations == 0


def test_validations_on_another_core_select_what_in_process_validation_selects(monkeypatch):
    import mindcavs.marl.dqn as dqn

    config = DQNConfig(**{**SMOKE.__dict__, "env_steps": 150, "eval_every": 50, "eval_random_episodes": 2})
    parallel = train(config)
    assert [v["env_step"] for v in parallel.validations] == [50, 100, 150]

    def no_pool(*_args, **_kwargs):
        raise OSError("no processes here")

    monkeypatch.setattr(dqn, "ProcessPoolExecutor", no_pool)
    alone = train(config)
    assert parallel.validations == alone.validations and parallel.selected_step == alone.selected_step
    a, b = _state(parallel), _state(alone)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_validation_worker_that_dies_is_replaced_by_validating_in_process(monkeypatch):
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    import mindcavs.marl.dqn as dqn

    class DeadPool:  # every validation handed to it is lost, as when the worker process is killed
        def __init__(self, *_args, **_kwargs):
            pass

        def submit(self, *_args, **_kwargs):
            lost = Future()
            lost.set_exception(BrokenProcessPool("worker killed"))
            return lost

        def shutdown(self, **_kwargs):
            pass

    config = DQNConfig(**{**SMOKE.__dict__, "env_steps": 100, "eval_every": 50, "eval_random_episodes": 2})
    monkeypatch.setattr(dqn, "ProcessPoolExecutor", DeadPool)
    rescued = train(config)
    monkeypatch.setattr(dqn, "ProcessPoolExecutor", lambda *_a, **_k: (_ for _ in ()).throw(OSError("none")))
    alone = train(config)
    assert [v["env_step"] for v in rescued.validations] == [50, 100]
    assert rescued.validations == alone.validations and rescued.selected_step == alone.selected_step
