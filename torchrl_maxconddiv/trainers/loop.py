"""The one training loop: set-up, resume, checkpoints, logs, evaluation, finish.

:func:`train_loop` runs every trainer. What differs between DQN, PPO and the
random baseline is an :class:`Algorithm`, built by the trainer's ``build``
function on the run's env: the policy the collector runs, the state its
checkpoints keep, and ``update``, called on every collected batch. The run's
intrinsic reward (:func:`~torchrl_maxconddiv.trainers.rewards.make_reward`)
is built here, and its learned part, if any, is trained here on every batch,
its parameters and optimiser in the checkpoints. The loop reads top to bottom::

    seed, reward, env, algorithm, collector, logger   (resume: load everything)
    for batch in collector:
        reward.update(batch); algorithm.update(batch)  # learn
        log; checkpoint (with a small evaluation) when due
    final evaluation, figures, metrics.json
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from torchrl_maxconddiv.trainers.collectors import (
    make_collector,
    restore_collector,
    snapshot_collector,
)
from torchrl_maxconddiv.trainers.config import RunConfig
from torchrl_maxconddiv.trainers.evaluate import checkpoint_eval, finish_run
from torchrl_maxconddiv.trainers.logs import (
    Progress,
    TrainStats,
    make_logger,
    restore_logger,
)
from torchrl_maxconddiv.trainers.resume import (
    load_rng_state,
    rng_state,
    seed_everything,
)
from torchrl_maxconddiv.trainers.rewards import RunningRewardStd, make_reward
from torchrl_maxconddiv.trainers.run_folder import CHECKPOINT_VERSION, RunFolder
from torchrl_maxconddiv.trainers.train_env import make_probe_env, make_train_env

__all__ = [
    "Algorithm",
    "checkpoint_due",
    "prepare_batch",
    "restore_training",
    "train_loop",
    "training_state",
]


@dataclass
class Algorithm:
    """What a trainer plugs into :func:`train_loop`.

    Attributes:
        policy: the module the collector runs and the evaluation evaluates;
            ``None``: uniform random actions.
        frames_per_batch (int): frames of one collected batch (all sub-envs).
        update: ``update(batch, frames) -> metrics``: learn from the batch
            just collected (``frames``: the count including it); the returned
            metrics are logged with the batch's. ``None``: nothing learns. The
            loop then gives the collector the policy's new weights.
        state (dict): checkpoint key -> object with ``state_dict`` /
            ``load_state_dict`` (networks, loss, optimiser, replay buffer).
        collector_kwargs (dict): more options of
            :class:`~torchrl.collectors.Collector` (``init_random_frames``).
        frames (int, optional): the frames the collector collects; ``None``:
            ``config.frames``. Fewer when the algorithm steps envs of its own
            (the mixture methods' density rollouts), which ``counts`` reports.
        eval_policy: the policy evaluated and saved, when not ``policy``
            (the mixture methods' whole mixture).
        counts: ``() -> dict``: more entries of ``metrics.json``.
        collect_policy: the module the collectors run, when not ``policy``: a
            faster twin of it under the collectors' random exploration (same
            parameters, same draws), such as PPO's
            :class:`~torchrl_maxconddiv.trainers.ppo.TensorActor`.
        rollouts: ``() -> [(index, data)]``: the rollouts of the algorithm's
            own envs since the last call (the mixture methods' density
            rollouts, ``data`` ``[T]``; ``index`` numbers them within the run,
            and a resumed run that repeats one gives it the same index).
    """

    policy: Callable | None
    frames_per_batch: int
    update: Callable[[TensorDictBase, int], Mapping[str, float]] | None = None
    state: dict[str, Any] = field(default_factory=dict)
    collector_kwargs: dict[str, Any] = field(default_factory=dict)
    frames: int | None = None
    eval_policy: Callable | None = None
    counts: Callable[[], Mapping[str, int]] | None = None
    collect_policy: Callable | None = None
    rollouts: Callable[[], list[tuple[int, TensorDictBase]]] | None = None


def train_loop(
    config: RunConfig,
    out: str | os.PathLike,
    build: Callable[[RunConfig, EnvBase], Algorithm],
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
    on_batch: Callable[[TensorDictBase, int], None] | None = None,
    on_rollout: Callable[[int, TensorDictBase], None] | None = None,
) -> dict[str, Any] | None:
    """Trains ``build``'s algorithm on the intrinsic reward, evaluates, writes ``out``.

    Args:
        config: the run's options (validated first: nothing is written for a
            bad one).
        out: the run folder (created; it must be new or empty unless ``resume``).
        build: ``build(config, env) -> Algorithm``, called once the env exists.

    Keyword Args:
        resume: continue the unfinished run in ``out`` from its newest
            checkpoint that loads (``config`` must be the one in
            ``out/config.json``); a damaged newer one is skipped with a warning.
        stop_after_batches: stop after this many batches of *this call*, as if
            the process were killed there (no checkpoint is written; the run
            stays unfinished), and return ``None``: for tests of resume.
        on_batch: ``on_batch(batch, frames)`` on every collected batch as the
            collector gave it (before :func:`prepare_batch` and any update;
            ``frames``: the count including it); it must not modify the batch.
            The exploration datasets (:mod:`torchrl_maxconddiv.offline`) use it.
        on_rollout: ``on_rollout(index, data)`` on every rollout of the
            algorithm's own envs (``Algorithm.rollouts``: the mixture methods'
            density rollouts, which count in ``config.frames`` too), after the
            update of the batch during which it ran; a resumed run calls it
            again for a repeated rollout, with the same ``index``.

    Returns:
        the final metrics (also in ``out/metrics.json``), or ``None`` when stopped
        by ``stop_after_batches``.
    """
    config.check()
    run = RunFolder(out)
    checkpoint = None
    if resume:
        run.open_for_resume()
        checkpoint = run.load_latest_checkpoint()
    else:
        run.create(config)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _loop(
            config, run, build, checkpoint, stop_after_batches, on_batch, on_rollout
        )
    finally:
        torch.set_num_threads(threads)


def _loop(
    config, run, build, checkpoint, stop_after_batches, on_batch=None, on_rollout=None
):
    seed_everything(config.seed)

    # The env: sub-envs stepped together; ("next", "reward") is the intrinsic
    # reward, whose learned part (ICM, RND) has its own loss and optimiser.
    probe = make_probe_env(config)
    reward = make_reward(config, probe)
    probe.close()
    env = make_train_env(config, reward.transform)

    # The algorithm's modules, then the collector that runs its policy: on
    # this env, or (config.collector) on workers that build their own share
    # of it (this env then only gave the algorithm its specs).
    algorithm = build(config, env)
    policy = algorithm.policy
    eval_policy = policy if algorithm.eval_policy is None else algorithm.eval_policy
    total_frames = config.frames if algorithm.frames is None else algorithm.frames
    collector = make_collector(
        config,
        policy if algorithm.collect_policy is None else algorithm.collect_policy,
        frames_per_batch=algorithm.frames_per_batch,
        total_frames=total_frames,
        env=env,
        collector_kwargs=algorithm.collector_kwargs,
        frames_done=0 if checkpoint is None else checkpoint["frames"],
        batches_done=0 if checkpoint is None else checkpoint["batches"],
    )
    if config.collector != "local":
        env.close()
    logger = make_logger(config, run)
    stats = TrainStats(config.env)
    state_holders = dict(algorithm.state)
    if reward.loss is not None or reward.regime is not None:
        state_holders["reward"] = reward
    scale = RunningRewardStd() if config.reward_norm == "std" else None
    if scale is not None:
        state_holders["reward_scale"] = scale

    batches, train_seconds, frames = 0, 0.0, 0
    if checkpoint is not None:  # every piece of state, the RNGs last
        batches, train_seconds = restore_training(
            checkpoint, state_holders, collector, env, logger, stats, run
        )
        frames = checkpoint["frames"]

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

    def own_rollouts() -> None:
        for index, data in algorithm.rollouts() if algorithm.rollouts else ():
            if on_rollout is not None:
                on_rollout(index, data)

    progress = Progress(total_frames, frames, config.progress_every)
    start = time.perf_counter()
    stopped, batches_this_call = False, 0
    try:
        for batch in collector:
            frames += batch.numel()
            batches += 1
            batches_this_call += 1

            if on_batch is not None:
                on_batch(batch, frames)
            # Learn: the reward's own networks, then the agent.
            prepare_batch(batch, config, stats, scale)
            extra = dict(reward.update(batch))
            if algorithm.update is not None:
                extra = {**algorithm.update(batch, frames), **extra}
            own_rollouts()
            if policy is not None:
                collector.update_policy_weights_()
            metrics = stats.log_batch(logger, batch, frames, extra)
            progress.update(frames, metrics)

            if checkpoint_due(frames, batch.numel(), config, total_frames):
                checkpoint_eval(config, eval_policy, logger, frames)
                save_checkpoint(frames)
            if (
                stop_after_batches is not None
                and batches_this_call >= stop_after_batches
            ):
                stopped = frames < total_frames
                break
    except BaseException:  # a dead worker, an interrupt: stop the others
        collector.shutdown()
        raise
    progress.close()
    train_seconds += time.perf_counter() - start
    collector.shutdown()
    if stopped:
        return None
    counts = dict(reward.run_counts())
    counts["reward_nonfinite_count"] = (
        counts.get("reward_nonfinite_count", 0) + stats.nonfinite
    )
    if algorithm.counts is not None:
        counts.update(algorithm.counts())
    return finish_run(
        config,
        run,
        eval_policy,
        frames=frames + counts.get("density_frames", 0),
        train_seconds=train_seconds,
        stats=stats,
        logger=logger,
        reward_counts=counts,
    )


def prepare_batch(
    batch: TensorDictBase,
    config: RunConfig,
    stats: TrainStats,
    scale: RunningRewardStd | None = None,
) -> None:
    """What every update sees, in place: non-finite rewards written as 0 and
    counted (:meth:`TrainStats.zero_nonfinite`); the reward divided by its
    running std with ``scale`` (``reward_norm="std"``); with
    ``config.terminal_as_truncation``, no terminal state
    (``("next", "terminated")`` False; ``done`` is left as it was)."""
    stats.zero_nonfinite(batch)
    if scale is not None:
        scale(batch)
    if config.terminal_as_truncation:
        batch.get(("next", "terminated")).fill_(False)


def restore_training(
    checkpoint: Mapping[str, Any],
    modules: Mapping[str, Any],
    collector: Any,
    env: EnvBase,
    logger: Any,
    stats: Any,
    run: RunFolder,
) -> tuple[int, float]:
    """Loads a checkpoint of :func:`training_state`; the RNGs last.

    ``modules`` maps checkpoint keys to the trainer's own state holders
    (networks, loss, optimiser, replay buffer). Returns ``(batches,
    train_seconds)``.
    """
    for name, module in modules.items():
        if name == "reward" and name not in checkpoint:
            continue  # a kernel reward's checkpoint from before its regime sums
        module.load_state_dict(checkpoint[name])
    restore_collector(collector, env, checkpoint["collector"])
    restore_logger(logger, checkpoint["logger"], run)
    stats.load_state_dict(checkpoint["stats"])
    load_rng_state(checkpoint["rng"])
    return checkpoint["batches"], checkpoint["train_seconds"]


def training_state(
    modules: Mapping[str, Any],
    collector: Any,
    env: EnvBase,
    logger: Any,
    stats: Any,
    *,
    frames: int,
    batches: int,
    train_seconds: float,
) -> dict[str, Any]:
    """Everything a run needs to continue identically, at a batch boundary."""
    return {
        "version": CHECKPOINT_VERSION,
        "frames": frames,
        "batches": batches,
        "train_seconds": train_seconds,
        **{name: module.state_dict() for name, module in modules.items()},
        "collector": snapshot_collector(collector, env),
        "logger": logger.state_dict(),
        "stats": stats.state_dict(),
        "rng": rng_state(),
    }


def checkpoint_due(
    frames: int, batch_frames: int, config: RunConfig, total: int | None = None
) -> bool:
    """Whether the batch that brought the count to ``frames`` ends on a checkpoint.

    True at the first batch boundary at or after every multiple of
    ``config.checkpoint_every``, and at the end of training (``total``
    collected frames; default ``config.frames``).
    """
    every = config.checkpoint_every
    total = config.frames if total is None else total
    return frames >= total or frames // every > (frames - batch_frames) // every
