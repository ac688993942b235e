"""Parameter-shared Double DQN on MarlHighwayEnv: every agent's transitions train the one Q-network they all use."""

from __future__ import annotations

import copy
import json
import logging
import math
import multiprocessing
import platform
import time
from collections.abc import Callable, Sequence
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from vehicle_agent.public import (
    ACTIONS,
    DECISION_STEPS,
    EGO_FEATURES,
    MAX_OTHERS,
    OBS_SIZE,
    OTHER_FEATURES,
    SPEED_STEP_MPS,
    build_network,
    sidecar_path,
)

from .env import DEFAULT_SCENARIOS, MarlHighwayEnv, RandomizationParams, RewardParams

log = logging.getLogger(__name__)

WEIGHTS_NAME = "marl_policy.pt"
CURVE_NAME = "learning_curve.png"
LOG_NAME = "training_log.json"


@dataclass(frozen=True)
class DQNConfig:
    """Hyper-parameters of one training run (the defaults are what the shipped weights were trained with)."""

    seed: int = 0
    env_steps: int = 50_000  # decisions (env.step calls); each yields one transition per live agent
    hidden_sizes: tuple[int, ...] = (128, 128)
    buffer_size: int = 200_000  # transitions
    batch_size: int = 128
    gamma: float = 0.97  # per 0.5 s decision: a ~16 s horizon
    lr: float = 5e-4
    learning_starts: int = 2_000  # env steps of pure exploration before the first update
    train_every: int = 1  # env steps per gradient step
    target_update: int = 1_000  # gradient steps between target-network copies
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.4  # share of env_steps over which epsilon decays linearly
    grad_clip: float = 10.0
    perception_noise: tuple[float, float] = (0.3, 0.1)  # σ of others' position [m] and speed [m/s] while training
    eval_every: int = 10_000  # env steps between greedy validations (0: none, the last weights are kept)
    eval_random_episodes: int = 30  # randomised validation episodes (fixed seed) besides the exact scenarios
    safety_filter: bool = True  # the node's safety filter in the training loop (MarlHighwayEnv.safety_filter)
    threads: int = 1  # torch threads: a 2x128 MLP is faster on one thread, and one thread is deterministic
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    reward: RewardParams = field(default_factory=RewardParams)
    # S1-S3 variants, and generated traffic in half of the episodes (docs/marl.md: trained on traffic without the
    # filter, a policy passed the in-process check and failed S1 in the stack)
    randomization: RandomizationParams = field(default_factory=lambda: RandomizationParams(traffic_fraction=0.5))


@dataclass
class TrainResult:
    """What a training run produced: the selected network and its history."""

    net: nn.Module
    config: DQNConfig
    episodes: int
    transitions: int
    episode_returns: list[float]  # mean over agents of each agent's undiscounted return, per training episode
    episode_success: list[bool]
    episode_end_steps: list[int]
    validations: list[dict[str, Any]]
    selected_step: int
    wall_time_s: float

    @property
    def final_mean_reward(self) -> float:
        """Mean episode return over the last 100 training episodes (exploration included)."""
        tail = self.episode_returns[-100:]
        return float(np.mean(tail)) if tail else float("nan")


class ReplayBuffer:
    """Fixed-size circular buffer of (obs, action, reward, next_obs, done) in numpy arrays."""

    def __init__(self, capacity: int, obs_size: int) -> None:
        self.obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.capacity = capacity
        self.size = 0
        self._next = 0

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, done: bool) -> None:
        i = self._next
        self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.dones[i] = (
            obs, action, reward, next_obs, float(done))
        self._next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, self.size, size=batch_size)
        return (torch.from_numpy(self.obs[idx]), torch.from_numpy(self.actions[idx]),
                torch.from_numpy(self.rewards[idx]), torch.from_numpy(self.next_obs[idx]),
                torch.from_numpy(self.dones[idx]))


def greedy_actions(net: nn.Module, obs: dict[str, np.ndarray], agents: Sequence[str]) -> dict[str, int]:
    """argmax-Q action of each agent (one batched forward pass)."""
    if not agents:
        return {}
    with torch.no_grad():
        q = net(torch.from_numpy(np.stack([obs[a] for a in agents])))
    return {a: int(i) for a, i in zip(agents, torch.argmax(q, dim=1).tolist(), strict=True)}


def validate(net: nn.Module, config: DQNConfig) -> dict[str, Any]:
    """Greedy episodes without perception noise: each scenario exactly as written, then randomised ones (fixed seed)."""
    env = MarlHighwayEnv(config.scenarios, reward=config.reward, randomization=config.randomization,
                         safety_filter=config.safety_filter, seed=config.seed + 10_000)
    exact: dict[str, bool] = {}
    returns: list[float] = []
    successes: list[bool] = []
    violations = 0
    episodes = [{"scenario": name, "randomize": False} for name in sorted(env.scenarios)]
    episodes += [{"randomize": True}] * config.eval_random_episodes
    for i, options in enumerate(episodes):
        obs, _ = env.reset(seed=config.seed + 10_000 + i, options=options)
        total = dict.fromkeys(env.agents, 0.0)  # this episode's agents (a traffic episode has its own fleet)
        frames = dict.fromkeys(env.agents, 0)
        while env.agents:
            obs, rewards, _te, _tr, infos = env.step(greedy_actions(net, obs, env.agents))
            for a, r in rewards.items():
                total[a] += r
                frames[a] = infos[a]["violation_frames"]
        ok = env.episode_success()
        violations += max(frames.values())
        if not options["randomize"]:
            exact[options["scenario"]] = ok
        successes.append(ok)
        returns.append(float(np.mean(list(total.values()))))
    success_rate = float(np.mean(successes))
    mean_violations = violations / len(episodes)
    return {"success_rate": success_rate, "mean_return": float(np.mean(returns)), "exact": exact,
            "violation_frames_per_episode": mean_violations,
            "score": success_rate - 0.01 * mean_violations + 0.001 * float(np.mean(returns))}


def _validate_state(state: dict[str, torch.Tensor], config: DQNConfig) -> dict[str, Any]:
    """`validate` of a network snapshot, in a worker process (torch set up as in training: same answers)."""
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    net = build_network(config.hidden_sizes)
    net.load_state_dict(state)
    net.eval()
    return validate(net, config)


class _Validations:
    """The periodic validations, run on another core while training goes on; collected in step order.

    A validation reads only its snapshot of the weights and its own seeded episodes, so where it runs changes
    nothing: the same results, the same selected network. Without a worker process it validates in process.
    """

    def __init__(self, config: DQNConfig) -> None:
        self.config = config
        self.done: list[tuple[dict[str, Any], dict[str, torch.Tensor]]] = []
        self._pending: list[tuple[int, dict[str, torch.Tensor], Future | dict[str, Any]]] = []
        self._pool: ProcessPoolExecutor | None = None
        try:
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        except (OSError, RuntimeError) as exc:  # no second process here: validate in process, slower
            log.warning("validating in process (%s)", exc)

    def submit(self, env_step: int, net: nn.Module) -> None:
        state = copy.deepcopy(net.state_dict())
        work: Future | dict[str, Any] | None = None
        if self._pool is not None:
            try:
                work = self._pool.submit(_validate_state, state, self.config)
            except BrokenExecutor as exc:  # the pool broke: the rest in process
                log.warning("validating in process (%s)", exc)
                self._pool = None
        self._pending.append((env_step, state, work if work is not None else _validate_state(state, self.config)))

    def collect(self, wait: bool = False) -> None:
        """Move finished validations (all of them with `wait`), in step order, to `done`."""
        while self._pending:
            env_step, state, work = self._pending[0]
            if isinstance(work, Future):
                if not wait and not work.done():
                    return
                try:
                    result = work.result()
                except BrokenExecutor as exc:  # the worker died: this one and the rest in process, same answers
                    log.warning("validating in process (%s)", exc)
                    self._pool = None
                    result = _validate_state(state, self.config)
            else:
                result = work
            result["env_step"] = env_step
            self.done.append((result, state))
            self._pending.pop(0)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def train(config: DQNConfig, progress: Callable[[int, dict[str, Any]], None] | None = None) -> TrainResult:
    """Train from `config.seed`; deterministic: the same config gives bit-identical weights on the same machine.

    `progress(env_step, stats)` is called after every env step (stats: epsilon, episodes, recent return and
    success, last validation).
    """
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    try:
        return _train(config, progress)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _train(config: DQNConfig, progress: Callable[[int, dict[str, Any]], None] | None) -> TrainResult:
    started = time.perf_counter()
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    env = MarlHighwayEnv(config.scenarios, reward=config.reward, randomization=config.randomization,
                         perception_noise=config.perception_noise, safety_filter=config.safety_filter,
                         seed=config.seed)
    net = build_network(config.hidden_sizes)
    target = copy.deepcopy(net)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.lr)
    buffer = ReplayBuffer(config.buffer_size, OBS_SIZE)

    obs, _ = env.reset(seed=config.seed)
    returns_now = dict.fromkeys(env.agents, 0.0)
    episode_returns: list[float] = []
    episode_success: list[bool] = []
    episode_end_steps: list[int] = []
    validations: list[dict[str, Any]] = []
    selected_step = config.env_steps
    checks = _Validations(config) if config.eval_every else None
    transitions = grad_steps = 0
    decay_steps = max(1, int(config.eps_fraction * config.env_steps))
    n_actions = len(ACTIONS)

    for t in range(config.env_steps):
        eps = config.eps_end + (config.eps_start - config.eps_end) * max(0.0, 1.0 - t / decay_steps)
        agents = list(env.agents)
        actions = greedy_actions(net, obs, agents)
        for a in agents:  # drawn for every agent every step, so the random stream does not depend on Q values
            explore, random_action = rng.random() < eps, int(rng.integers(n_actions))
            if explore:
                actions[a] = random_action
        next_obs, rewards, terminated, truncated, _infos = env.step(actions)
        for a in agents:
            # truncation (timeout) is not a terminal state of the task: bootstrap through it
            buffer.add(obs[a], actions[a], rewards[a], next_obs[a], terminated[a])
            returns_now[a] += rewards[a]
            transitions += 1
        obs = {a: next_obs[a] for a in env.agents}
        if not env.agents:
            episode_returns.append(float(np.mean(list(returns_now.values()))))
            episode_success.append(env.episode_success())
            episode_end_steps.append(t + 1)
            obs, _ = env.reset()
            returns_now = dict.fromkeys(env.agents, 0.0)

        if t >= config.learning_starts and t % config.train_every == 0 and buffer.size >= config.batch_size:
            _update(net, target, optimiser, buffer, rng, config)
            grad_steps += 1
            if grad_steps % config.target_update == 0:
                target.load_state_dict(net.state_dict())

        if checks is not None and (t + 1) % config.eval_every == 0:
            checks.submit(t + 1, net)
        if checks is not None and progress is not None:
            checks.collect()
        if progress is not None:
            tail = episode_returns[-100:]
            progress(t + 1, {
                "epsilon": eps, "episodes": len(episode_returns),
                "mean_return": float(np.mean(tail)) if tail else float("nan"),
                "success": float(np.mean(episode_success[-100:])) if episode_success else float("nan"),
                "validation": checks.done[-1][0] if checks is not None and checks.done else None,
            })
    best_score, best_state = -math.inf, None
    if checks is not None:
        try:
            checks.collect(wait=True)
        finally:
            checks.close()
        for result, state in checks.done:
            validations.append(result)
            if result["score"] >= best_score:  # ties go to the later (longer trained) network
                best_score, best_state, selected_step = result["score"], state, result["env_step"]
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return TrainResult(net=net, config=config, episodes=len(episode_returns), transitions=transitions,
                       episode_returns=episode_returns, episode_success=episode_success,
                       episode_end_steps=episode_end_steps, validations=validations, selected_step=selected_step,
                       wall_time_s=time.perf_counter() - started)


def _update(net: nn.Module, target: nn.Module, optimiser: torch.optim.Optimizer, buffer: ReplayBuffer,
            rng: np.random.Generator, config: DQNConfig) -> None:
    """One Double-DQN gradient step (Huber loss): the online net picks the next action, the target net values it."""
    obs, actions, rewards, next_obs, dones = buffer.sample(rng, config.batch_size)
    with torch.no_grad():
        next_actions = net(next_obs).argmax(dim=1, keepdim=True)
        next_q = target(next_obs).gather(1, next_actions).squeeze(1)
        y = rewards + config.gamma * (1.0 - dones) * next_q
    q = net(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = nn.functional.smooth_l1_loss(q, y)
    optimiser.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
    optimiser.step()


def metadata(result: TrainResult, evaluation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON sidecar of a weights file: observation / action spec, training seed and budget, results."""
    cfg = result.config
    return {
        "format": "mindcavs-marl-policy/1",
        "algorithm": "parameter-shared Double DQN (Huber loss, hard target updates)",
        "network": "MLP, ReLU",
        "hidden_sizes": list(cfg.hidden_sizes),
        "observation": {
            "size": OBS_SIZE, "max_others": MAX_OTHERS, "ego_features": list(EGO_FEATURES),
            "other_features": list(OTHER_FEATURES), "source": "shared vehicle states (the tick's BSMs)",
        },
        "actions": list(ACTIONS),
        "decision_steps": DECISION_STEPS,
        "decision_period_s": round(DECISION_STEPS * 0.1, 6),
        "speed_step_mps": SPEED_STEP_MPS,
        "training": {
            "seed": cfg.seed,
            "command": f"mindcavs train-marl --seed {cfg.seed} --env-steps {cfg.env_steps}"
                       f" --traffic-fraction {cfg.randomization.traffic_fraction:g}"
                       + (" --safety-filter" if cfg.safety_filter else " --no-safety-filter"),
            "env_steps": cfg.env_steps,
            "episodes": result.episodes,
            "transitions": result.transitions,
            "final_mean_reward": round(result.final_mean_reward, 4),
            "final_success_rate": round(float(np.mean(result.episode_success[-100:])), 4)
            if result.episode_success else None,
            "selected_env_step": result.selected_step,
            "selected_validation": next((v for v in result.validations if v["env_step"] == result.selected_step),
                                        None),
            "wall_time_s": round(result.wall_time_s, 1),
            "config": _jsonable(asdict(cfg)),
        },
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__},
        "evaluation": evaluation,
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def save(result: TrainResult, out: Path, evaluation: dict[str, Any] | None = None) -> Path:
    """Write the weights (state_dict), their JSON sidecar, the training log and the learning curve into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_NAME
    torch.save(result.net.state_dict(), weights)
    sidecar_path(weights).write_text(json.dumps(metadata(result, evaluation), indent=2) + "\n", encoding="utf-8")
    log = {"episode_returns": result.episode_returns, "episode_success": result.episode_success,
           "episode_end_steps": result.episode_end_steps, "validations": result.validations}
    (out / LOG_NAME).write_text(json.dumps(log) + "\n", encoding="utf-8")
    plot_learning_curve(result, out / CURVE_NAME)
    return weights


def plot_learning_curve(result: TrainResult, path: Path, window: int = 100) -> None:
    """Training return (moving mean over `window` episodes) and greedy validation success against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_s) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    steps = np.asarray(result.episode_end_steps)
    rets = np.asarray(result.episode_returns)
    succ = np.asarray(result.episode_success, dtype=float)
    if len(rets):
        kernel = np.ones(min(window, len(rets))) / min(window, len(rets))
        ax_r.plot(steps, rets, ".", ms=1.5, alpha=0.25, color="tab:blue", label="episode return")
        ax_r.plot(steps[len(kernel) - 1:], np.convolve(rets, kernel, mode="valid"), color="tab:blue",
                  label=f"mean of {len(kernel)} episodes")
        ax_s.plot(steps[len(kernel) - 1:], np.convolve(succ, kernel, mode="valid"), color="tab:blue",
                  label=f"training success (ε-greedy, mean of {len(kernel)})")
    if result.validations:
        vs = [v["env_step"] for v in result.validations]
        ax_s.plot(vs, [v["success_rate"] for v in result.validations], "o-", color="tab:orange",
                  label="greedy validation success")
        ax_r.plot(vs, [v["mean_return"] for v in result.validations], "o-", color="tab:orange",
                  label="greedy validation return")
        ax_s.axvline(result.selected_step, color="gray", ls="--", lw=1, label="selected weights")
    if len(rets):  # a few crash episodes would otherwise squash the curve
        ax_r.set_ylim(bottom=float(np.percentile(rets, 1)) - 2.0)
    ax_r.set_ylabel("return per agent")
    ax_r.legend(loc="lower right", fontsize=8)
    ax_r.grid(alpha=0.3)
    ax_s.set_ylabel("episodes with every goal reached")
    ax_s.set_xlabel("environment steps (decisions of 0.5 s)")
    ax_s.set_ylim(-0.02, 1.02)
    ax_s.legend(loc="lower right", fontsize=8)
    ax_s.grid(alpha=0.3)
    fig.suptitle(f"MARL baseline: parameter-shared Double DQN, seed {result.config.seed}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
