"""The random baseline: the same env, budget, logs and evaluation, uniform actions.

Every experiment compares with it in one command (``maxconddiv train --method
random``). The collector runs uniform random actions through the same batched
env as the trainers (MaxCondDiv included, so ``train/intrinsic_reward`` says how
much reward a random walk earns), and the evaluation runs uniform random
actions for ``eval_steps`` steps.

Examples:
    >>> import tempfile
    >>> config = RandomConfig(env="mountaincar", frames=100, num_envs=2,
    ...                       eval_steps=50, checkpoint_eval_steps=0,
    ...                       progress_every=0)
    >>> with tempfile.TemporaryDirectory() as out:
    ...     metrics = train_random(config, out + "/run")
    >>> metrics["method"], metrics["frames"]
    ('random', 100)
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import torch
from torchrl.collectors import Collector

from torchrl_maxconddiv.trainers.common import (
    ConfigError,
    Progress,
    RunConfig,
    RunFolder,
    TrainStats,
    batch_frames,
    check_config,
    check_int,
    checkpoint_due,
    checkpoint_eval,
    finish_run,
    load_checkpoint,
    make_logger,
    make_train_env,
    random_policy,
    restore_training,
    seed_everything,
    training_state,
)

__all__ = ["RandomConfig", "train_random"]


@dataclass
class RandomConfig(RunConfig):
    """Uniform random actions; only the batch size is its own."""

    #: Frames per collected batch, all sub-envs together (a multiple of
    #: ``num_envs``).
    frames_per_batch: int = 100

    @property
    def algorithm(self) -> str:
        return "random"

    @property
    def method(self) -> str:
        return "random"

    def resolved(self) -> dict[str, Any]:
        return {"frames_per_batch": batch_frames(self.frames_per_batch, self)}


def check_random_config(config: RandomConfig) -> None:
    """Validates a :class:`RandomConfig`; raises ``ConfigError`` naming the field."""
    check_config(config)
    check_int("frames_per_batch", config.frames_per_batch, 1)
    if config.frames_per_batch % config.num_envs:
        raise ConfigError(
            "frames_per_batch",
            f"must be a multiple of num_envs={config.num_envs}, got "
            f"{config.frames_per_batch}.",
        )


def train_random(
    config: RandomConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Runs the random baseline; same arguments and result as ``train_dqn``."""
    check_random_config(config)
    run = RunFolder(out)
    checkpoint = load_checkpoint(run.open_for_resume()[1]) if resume else None
    if not resume:
        run.create(config)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(config, run, checkpoint, stop_after_batches)
    finally:
        torch.set_num_threads(threads)


def _train(config, run, checkpoint, stop_after_batches):
    seed_everything(config.seed)
    env = make_train_env(config)
    policy = random_policy(env)
    collector = Collector(
        env,
        policy,
        frames_per_batch=batch_frames(config.frames_per_batch, config),
        total_frames=config.frames,
        auto_register_policy_transforms=False,
    )
    logger = make_logger(config, run)
    stats = TrainStats(config.env)
    batches, train_seconds = 0, 0.0

    state_holders: dict = {}  # the random policy has no state
    if checkpoint is not None:  # every piece of state, the RNGs last
        batches, train_seconds = restore_training(
            checkpoint, state_holders, collector, env, logger, stats, run
        )

    def save_checkpoint(frames: int) -> None:
        elapsed = train_seconds + time.perf_counter() - start
        state = training_state(
            state_holders,
            collector,
            env,
            logger,
            stats,
            frames=frames,
            batches=batches,
            train_seconds=elapsed,
        )
        run.save_checkpoint(state, frames)

    frames = 0 if checkpoint is None else checkpoint["frames"]
    progress = Progress(config.frames, frames, config.progress_every)
    start = time.perf_counter()
    stopped, batches_this_call = False, 0
    for batch in collector:
        frames += batch.numel()
        batches += 1
        batches_this_call += 1
        metrics = stats.log_batch(logger, batch, frames)
        progress.update(frames, metrics)
        if checkpoint_due(frames, batch.numel(), config):
            checkpoint_eval(config, None, logger, frames)
            save_checkpoint(frames)
        if stop_after_batches is not None and batches_this_call >= stop_after_batches:
            stopped = frames < config.frames
            break
    progress.close()
    train_seconds += time.perf_counter() - start
    collector.shutdown()
    if stopped:
        return None
    return finish_run(
        config,
        run,
        None,
        frames=frames,
        train_seconds=train_seconds,
        stats=stats,
        logger=logger,
    )
