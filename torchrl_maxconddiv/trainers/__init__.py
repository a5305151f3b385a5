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
import shutil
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
from torchrl_maxconddiv.trainers.run_folder import (
    RunFolder,
    load_checkpoint,
    write_json,
)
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
    "extend",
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


def extend(
    source: str | os.PathLike,
    out: str | os.PathLike,
    frames: int,
    *,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Continues the finished run ``source`` to a budget of ``frames``, in ``out``.

    The run that the same config with ``frames`` gives from scratch, bit for
    bit (tested): no trainer's schedule reads the budget (DQN's epsilon
    decays over ``eps_decay_frames``; PPO has none), so training on from a
    checkpoint of ``source`` takes the same steps. Not from its final
    checkpoint (training had ended there: the collector's envs are closed and
    its last batch truncated), but from the one before it, which a finished
    run keeps: ``out`` gets ``source``'s config with the new ``frames``, its
    checkpoints and policy snapshots up to that one and its logs, then
    resumes from it (``checkpoint_every`` frames are trained again). ``source``
    is left as it is; called again on an unfinished ``out``, it resumes it.
    The mixture methods (``msee``, ``maxrenyi``) are refused: their stages
    are shares of the budget.

    Returns:
        the metrics (also in ``out/metrics.json``), or ``None`` when stopped
        by ``stop_after_batches`` (as :func:`train_loop`).

    Raises:
        FileNotFoundError: ``source`` is not a finished run, or keeps no
            checkpoint before its final one.
        FileExistsError: ``out`` holds another run.
        ConfigError: ``frames`` not above the source's, or a mixture method.
    """
    src = RunFolder(source)
    if not src.is_finished():
        raise FileNotFoundError(f"{src.path} is not a finished run: nothing to extend.")
    config = config_from_dict(src.read_config())
    if (
        isinstance(frames, bool)
        or not isinstance(frames, int)
        or frames <= config.frames
    ):
        raise ConfigError(
            "frames",
            f"must be an integer above the source run's {config.frames}, "
            f"got {frames!r}.",
        )
    if config.method in MIXTURE_METHODS:
        raise ConfigError(
            "frames",
            f"a {config.method} run cannot be extended: its policies' stages are "
            "shares of the budget; train it with the new budget instead.",
        )
    longer = dataclasses.replace(config, frames=frames)
    longer.check()
    dst = RunFolder(out)
    if (dst.path / RunFolder.CONFIG).is_file():
        if config_from_dict(dst.read_config()) != longer:
            raise FileExistsError(f"{dst.path} holds another run.")
        if dst.is_finished():
            return dst.read_metrics()
        return train(
            longer, dst.path, resume=True, stop_after_batches=stop_after_batches
        )
    mid_run = src.checkpoint_paths()[:-1]  # the last one is the end of training
    if not mid_run:
        raise FileNotFoundError(
            f"{src.path} keeps no checkpoint before its final one: train the "
            "longer run from scratch."
        )
    start = mid_run[-1]
    dst.check_new()
    stage = dst.path.with_name(dst.path.name + ".extending")
    if stage.exists():
        shutil.rmtree(stage)
    (stage / "checkpoints").mkdir(parents=True)
    for path in src.checkpoints.iterdir():
        if path.suffix == ".pt" and _frames_of(path) <= _frames_of(start):
            shutil.copy2(path, stage / "checkpoints" / path.name)
    if src.logs.is_dir():
        shutil.copytree(src.logs, stage / "logs")
    write_json(stage / RunFolder.CONFIG, longer.to_dict())
    if dst.path.exists():
        dst.path.rmdir()  # check_new made it (empty)
    os.replace(stage, dst.path)
    return train(longer, dst.path, resume=True, stop_after_batches=stop_after_batches)


def _frames_of(path: Path) -> int:
    """The frame count in a checkpoint's name (``*frames_<N>.pt``)."""
    return int(path.stem.rsplit("_", 1)[-1])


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
