"""Training pipelines: DQN (discrete envs), PPO (MuJoCo) and the random baseline.

Each trainer takes a typed config and a run folder, and leaves in the folder
``config.json``, ``checkpoints/``, TorchRL's CSV logs in ``logs/``, figures in
``figures/`` and, last, ``metrics.json``. :func:`default_config` picks the
trainer the paper uses for an env (Q-learning for MountainCar and the maze,
PPO for MuJoCo) or the random baseline; :func:`train` runs any config. See
``docs/training.md``.

Examples:
    >>> config = default_config("mountaincar", "maxconddiv", frames=1000)
    >>> type(config).__name__, config.gamma, config.frames
    ('DQNConfig', 0.9, 1000)
    >>> type(default_config("ant", "maxconddiv")).__name__
    'PPOConfig'
    >>> default_config("ant", "random").algorithm
    'random'
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.trainers.config import (
    METHODS,
    MIXTURE_METHODS,
    ConfigError,
    RunConfig,
)
from torchrl_maxconddiv.trainers.dqn import (
    DQNConfig,
    build_dqn,
    make_dqn_policy,
    train_dqn,
)
from torchrl_maxconddiv.trainers.evaluate import evaluate_policy
from torchrl_maxconddiv.trainers.loop import Algorithm, train_loop
from torchrl_maxconddiv.trainers.mixture import MixturePolicy
from torchrl_maxconddiv.trainers.ppo import (
    PPOConfig,
    build_ppo,
    make_ppo_modules,
    train_ppo,
)
from torchrl_maxconddiv.trainers.random_baseline import (
    RandomConfig,
    build_random,
    train_random,
)
from torchrl_maxconddiv.trainers.run_folder import RunFolder, load_checkpoint
from torchrl_maxconddiv.trainers.train_env import make_eval_env

__all__ = [
    "ALGORITHMS",
    "METHODS",
    "MIXTURE_METHODS",
    "Algorithm",
    "ConfigError",
    "DQNConfig",
    "PPOConfig",
    "RandomConfig",
    "RunConfig",
    "RunFolder",
    "check",
    "config_class",
    "config_from_dict",
    "default_config",
    "evaluate_run",
    "load_policy",
    "train",
    "train_dqn",
    "train_loop",
    "train_ppo",
    "train_random",
]

#: ``algorithm`` name -> (config class, the algorithm's part of the loop).
ALGORITHMS: dict[str, tuple[type[RunConfig], Callable[..., Algorithm]]] = {
    "dqn": (DQNConfig, build_dqn),
    "ppo": (PPOConfig, build_ppo),
    "random": (RandomConfig, build_random),
}


def config_class(env: str, method: str = "maxconddiv") -> type[RunConfig]:
    """The config class of ``method`` on ``env``: the random baseline's, or the
    trainer the paper uses for the env (:func:`~torchrl_maxconddiv.envs.env_facts`).
    """
    if method not in METHODS:
        raise ConfigError(
            "method", f"must be one of {', '.join(METHODS)}, got {method!r}."
        )
    if method == "random":
        return RandomConfig
    try:
        trainer = env_facts(env).trainer
    except ValueError:
        trainer = "dqn"  # the env check names the bad env
    return ALGORITHMS[trainer][0]


def default_config(env: str, method: str = "maxconddiv", **options: Any) -> RunConfig:
    """The config of ``method`` on ``env``, the other options at their defaults.

    Every intrinsic reward of :data:`METHODS` trains DQN on the discrete envs
    (maze, open grid, MountainCar) and PPO on MuJoCo; ``"random"`` is the random
    baseline. ``options`` are config fields (``frames=...``); an unknown one
    raises :class:`ConfigError`.
    """
    cls = config_class(env, method)
    names = {f.name for f in dataclasses.fields(cls)}
    for name in options:
        if name not in names:
            raise ConfigError(name, f"is not an option of {cls.__name__}.")
    return cls(env=env, method=method, **options)


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuilds a config from ``config.json``'s content (``RunConfig.to_dict``)."""
    algorithm = data.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r} in config.json.")
    cls = ALGORITHMS[algorithm][0]
    values = dict(data["config"])
    if algorithm == "ppo":  # runs made before PPOConfig.variant used this PPO
        values.setdefault("variant", "tanh_normal")
    for f in dataclasses.fields(cls):
        if isinstance(values.get(f.name), list):
            values[f.name] = tuple(values[f.name])
    return cls(**values)


def check(config: RunConfig) -> None:
    """Validates ``config``; raises :class:`ConfigError` naming the bad field."""
    config.check()


def train(
    config: RunConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
    on_batch: Callable[[Any, int], None] | None = None,
    on_rollout: Callable[[int, Any], None] | None = None,
) -> dict[str, Any] | None:
    """Runs the trainer of ``config`` (DQN, PPO or the random baseline);
    ``on_batch(batch, frames)`` sees every collected batch and
    ``on_rollout(index, data)`` every rollout of the trainer's own envs
    (:func:`train_loop`)."""
    return train_loop(
        config,
        out,
        ALGORITHMS[config.algorithm][1],
        resume=resume,
        stop_after_batches=stop_after_batches,
        on_batch=on_batch,
        on_rollout=on_rollout,
    )


def load_policy(
    run: str | os.PathLike, checkpoint: str | os.PathLike | None = None
) -> tuple[RunConfig, Any]:
    """The config of a run folder and its policy at ``checkpoint`` (default: latest).

    ``checkpoint`` is a file of ``checkpoints/`` (a full checkpoint or a
    ``policy_frames_*.pt`` snapshot; default: the latest full checkpoint, else
    the latest snapshot). The random baseline's policy is ``None``.
    """
    folder = RunFolder(run)
    config = config_from_dict(folder.read_config())
    if config.algorithm == "random":
        return config, None
    path = Path(checkpoint) if checkpoint is not None else folder.latest_policy()
    if path is None:
        raise FileNotFoundError(f"{folder.path} holds no checkpoint.")
    state = load_checkpoint(path) if path.name.startswith("frames_") else None
    if state is None:
        state = torch.load(path, weights_only=False)
    env = make_eval_env(config, config.seed)
    if config.method in MIXTURE_METHODS:
        policy = MixturePolicy(
            env.action_spec_unbatched, lambda: _make_policy(config, env)
        )
    else:
        policy = _make_policy(config, env)
    env.close()
    policy.load_state_dict(state["policy"])
    return config, policy


def _make_policy(config: RunConfig, env) -> Any:
    if config.algorithm == "dqn":
        return make_dqn_policy(config, env)[2]
    return make_ppo_modules(config, env)[0]


def evaluate_run(
    run: str | os.PathLike,
    *,
    checkpoint: str | os.PathLike | None = None,
    steps: int | None = None,
    seed: int | None = None,
    exploration: str | None = None,
) -> tuple[dict[str, Any], list]:
    """Evaluates a run's policy again (other steps, seed or exploration mode).

    Runs with ``config.threads`` torch threads, as training does.
    Returns the metrics (as in ``metrics.json``) and the episodes' states.
    """
    config, policy = load_policy(run, checkpoint)
    if exploration is not None:
        config.eval_exploration = exploration
    steps = config.eval_steps if steps is None else steps
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        metrics, episodes = evaluate_policy(config, policy, steps, seed=seed)
    finally:
        torch.set_num_threads(threads)
    return metrics, episodes
