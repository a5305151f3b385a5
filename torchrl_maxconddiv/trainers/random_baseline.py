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
from dataclasses import dataclass
from typing import Any

from torchrl.envs import EnvBase

from torchrl_maxconddiv.trainers.config import (
    ConfigError,
    RunConfig,
    batch_frames,
    check_config,
    check_int,
)
from torchrl_maxconddiv.trainers.loop import Algorithm, train_loop

__all__ = ["RandomConfig", "build_random", "check_random_config", "train_random"]


@dataclass
class RandomConfig(RunConfig):
    """Uniform random actions; only the batch size is its own."""

    #: Always ``"random"``.
    method: str = "random"
    #: Frames per collected batch, all sub-envs together (a multiple of
    #: ``num_envs``).
    frames_per_batch: int = 100

    @property
    def algorithm(self) -> str:
        return "random"

    def resolved(self) -> dict[str, Any]:
        return {"frames_per_batch": batch_frames(self.frames_per_batch, self)}

    def check(self) -> None:
        check_random_config(self)


def check_random_config(config: RandomConfig) -> None:
    """Validates a :class:`RandomConfig`; raises ``ConfigError`` naming the field."""
    check_config(config)
    if config.method != "random":
        raise ConfigError("method", f"must be 'random', got {config.method!r}.")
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
    return train_loop(
        config, out, build_random, resume=resume, stop_after_batches=stop_after_batches
    )


def build_random(config: RandomConfig, env: EnvBase) -> Algorithm:
    """The random baseline's part of the loop: uniform actions, nothing to learn."""
    return Algorithm(None, batch_frames(config.frames_per_batch, config))
