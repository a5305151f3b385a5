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

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from torchrl_maxconddiv.trainers.common import (
    ConfigError,
    RunConfig,
    RunFolder,
    evaluate_policy,
    load_checkpoint,
    make_eval_env,
)
from torchrl_maxconddiv.trainers.dqn import (
    DQNConfig,
    check_dqn_config,
    make_dqn_policy,
    train_dqn,
)
from torchrl_maxconddiv.trainers.ppo import (
    PPOConfig,
    check_ppo_config,
    make_ppo_modules,
    train_ppo,
)
from torchrl_maxconddiv.trainers.random_baseline import (
    RandomConfig,
    check_random_config,
    train_random,
)

__all__ = [
    "ALGORITHMS",
    "METHODS",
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
    "train_ppo",
    "train_random",
]

#: ``algorithm`` name -> (config class, train function, config check).
ALGORITHMS: dict[str, tuple[type[RunConfig], Callable[..., Any], Callable]] = {
    "dqn": (DQNConfig, train_dqn, check_dqn_config),
    "ppo": (PPOConfig, train_ppo, check_ppo_config),
    "random": (RandomConfig, train_random, check_random_config),
}
#: What ``--method`` accepts.
METHODS = ("maxconddiv", "random")


def default_config(env: str, method: str = "maxconddiv", **options: Any) -> RunConfig:
    """The config of ``method`` on ``env``, the other options at their defaults.

    ``"maxconddiv"`` trains DQN on the discrete envs (maze, open grid,
    MountainCar) and PPO on MuJoCo; ``"random"`` is the random baseline.
    ``options`` are config fields (``frames=...``); an unknown one raises
    :class:`ConfigError`.
    """
    if method not in METHODS:
        raise ConfigError(
            "method", f"must be one of {', '.join(METHODS)}, got {method!r}."
        )
    if method == "random":
        cls = RandomConfig
    elif env in ("hopper", "halfcheetah", "ant"):
        cls = PPOConfig
    else:
        cls = DQNConfig
    names = {f.name for f in _fields(cls)}
    for name in options:
        if name not in names:
            raise ConfigError(name, f"is not an option of {cls.__name__}.")
    return cls(env=env, **options)


def _fields(cls):
    import dataclasses

    return dataclasses.fields(cls)


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuilds a config from ``config.json``'s content (``RunConfig.to_dict``)."""
    algorithm = data.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r} in config.json.")
    cls = ALGORITHMS[algorithm][0]
    values = dict(data["config"])
    for f in _fields(cls):
        if isinstance(values.get(f.name), list):
            values[f.name] = tuple(values[f.name])
    return cls(**values)


def check(config: RunConfig) -> None:
    """Validates ``config``; raises :class:`ConfigError` naming the bad field."""
    ALGORITHMS[config.algorithm][2](config)


def config_class(env: str, method: str = "maxconddiv") -> type[RunConfig]:
    """The config class :func:`default_config` uses for ``env`` and ``method``."""
    if method not in METHODS:
        raise ConfigError(
            "method", f"must be one of {', '.join(METHODS)}, got {method!r}."
        )
    if method == "random":
        return RandomConfig
    return PPOConfig if env in ("hopper", "halfcheetah", "ant") else DQNConfig


def train(
    config: RunConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Runs the trainer of ``config`` (DQN, PPO or the random baseline)."""
    return ALGORITHMS[config.algorithm][1](
        config, out, resume=resume, stop_after_batches=stop_after_batches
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
    if config.algorithm == "dqn":
        policy = make_dqn_policy(config, env)[2]
    else:
        policy = make_ppo_modules(config, env)[0]
    env.close()
    policy.load_state_dict(state["policy"])
    return config, policy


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
