"""Evaluation of a run's policy: at each checkpoint and at the end (``finish_run``).

The evaluation runs on a fresh env seeded ``seed + 10_000``, ignoring ``done``,
under a forked torch RNG, and counts the states visited
(:func:`~torchrl_maxconddiv.evaluation.evaluate_episodes`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_maxconddiv.evaluation import evaluate_episodes, rollout_episodes
from torchrl_maxconddiv.trainers.config import RunConfig
from torchrl_maxconddiv.trainers.logs import TrainStats
from torchrl_maxconddiv.trainers.plots import (
    plot_kde,
    plot_learning_curves,
    plot_states,
)
from torchrl_maxconddiv.trainers.run_folder import EVAL_STATES, RunFolder, save_episodes
from torchrl_maxconddiv.trainers.train_env import (
    eval_state_key,
    make_eval_env,
    random_policy,
)

__all__ = [
    "EVAL_SEED_OFFSET",
    "checkpoint_eval",
    "evaluate_policy",
    "finish_run",
]

EVAL_SEED_OFFSET = 10_000

_EXPLORATION = {
    "random": ExplorationType.RANDOM,
    "deterministic": ExplorationType.DETERMINISTIC,
}


def evaluate_policy(
    config: RunConfig,
    policy: Callable | None,
    steps: int,
    *,
    seed: int | None = None,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Runs ``policy`` (``None``: random actions) ``steps`` steps, ignoring done.

    On a fresh :func:`make_eval_env` seeded ``config.seed + 10_000`` (or
    ``seed``), under a forked torch RNG (training's generators are left as
    they were), with ``config.eval_exploration``. Returns
    :func:`~torchrl_maxconddiv.evaluation.evaluate_episodes` and the episodes.
    """
    seed = config.seed + EVAL_SEED_OFFSET if seed is None else seed
    env = make_eval_env(config, seed)
    if policy is None:
        policy = random_policy(env)
    try:
        with (
            torch.no_grad(),
            set_exploration_type(_EXPLORATION[config.eval_exploration]),
        ):
            episodes = rollout_episodes(
                env, steps, policy, seed=seed, key=eval_state_key(config)
            )
    finally:
        env.close()
    return evaluate_episodes(config.env, episodes), episodes


def checkpoint_eval(
    config: RunConfig, policy: Callable | None, logger: Any, frames: int
) -> None:
    """The small evaluation of a checkpoint, logged as ``checkpoint/*``."""
    if config.checkpoint_eval_steps == 0:
        return
    metrics, _ = evaluate_policy(config, policy, config.checkpoint_eval_steps)
    for key in ("visited_cells", "visited_pct", "entropy"):
        logger.log_scalar(f"checkpoint/{key}", float(metrics[key]), step=frames)


def _json_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, (int, np.integer)):
            out[key] = int(value)
        else:
            out[key] = float(value)
    return out


def finish_run(
    config: RunConfig,
    run: RunFolder,
    policy: Callable | None,
    *,
    frames: int,
    train_seconds: float,
    stats: TrainStats,
    logger: Any,
    reward_counts: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The final evaluation, the figures, then ``metrics.json`` (last).

    ``reward_counts`` (:meth:`IntrinsicReward.run_counts`) go into the metrics
    as they are.
    """
    # Closing a batched env (the collector's shutdown) sets torch's thread count
    # to min(initial, current + workers) in TorchRL 0.15: set the run's again.
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    metrics, episodes = evaluate_policy(config, policy, config.eval_steps)
    eval_seconds = time.perf_counter() - start
    logger.flush()
    save_episodes(episodes, run.path / EVAL_STATES)
    plot_states(config.env, episodes, run.figures / "states.png")
    plot_kde(config.env, episodes, run.figures / "states_kde.png")
    if config.logger == "csv":
        plot_learning_curves(run, run.figures / "learning_curves.png")
    result = {
        "env": config.env,
        "method": config.method,
        "algorithm": config.algorithm,
        "seed": config.seed,
        "frames": frames,
        "eval_steps": config.eval_steps,
        "eval_exploration": config.eval_exploration,
        **_json_metrics(metrics),
        "train_intrinsic_reward_last_batch": stats.last.get(
            "train/intrinsic_reward", float("nan")
        ),
        "train_visited_cells": int(stats.visited.sum()),
        "train_episodes": stats.episodes,
        **dict(reward_counts or {}),
        "train_seconds": round(train_seconds, 3),
        "eval_seconds": round(eval_seconds, 3),
        "frames_per_second": round(frames / max(train_seconds, 1e-9), 1),
    }
    run.finish(result)
    return result
