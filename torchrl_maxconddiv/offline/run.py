"""``maxconddiv offline``: an offline learner on a dataset, scored on the real env.

:func:`run_offline` trains the algorithm of
:func:`~torchrl_maxconddiv.offline.learners.build_learner` on a dataset's
task reward for ``steps`` gradient steps, evaluates its policy every
``steps // 10`` steps (and at the end) on the real env
(:func:`evaluate_return`: whole episodes of ``make_env(env,
maxconddiv=False)``, the policy acting deterministically, the return of the
task reward), and writes into its folder ``config.json``, ``evaluations.csv``,
``checkpoints/`` and, last, ``metrics.json``::

    {"score": final mean return, "best_score": best mean return,
     "normalized_score": ..., "best_normalized_score": ...}   # with a reference

A reference ``{"online": ..., "random": ...}`` (the online agent's and the
random policy's scores, :mod:`~torchrl_maxconddiv.offline.online`) gives the
normalised score ``(score - random) / (online - random)`` (D4RL's).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_maxconddiv.envs import env_facts, make_env
from torchrl_maxconddiv.offline.dataset import (
    load_transitions,
    read_metadata,
    task_reward,
)
from torchrl_maxconddiv.offline.learners import (
    OfflineConfig,
    build_learner,
    legacy_loss_function,
    observation_stats,
)
from torchrl_maxconddiv.trainers.evaluate import EVAL_SEED_OFFSET
from torchrl_maxconddiv.trainers.run_folder import (
    atomic_torch_save,
    atomic_write,
    write_json,
)

__all__ = ["evaluate_return", "normalized", "run_offline"]

_CHECKPOINT = "checkpoints/latest.pt"


def evaluate_return(
    env: str,
    policy: Callable | None,
    episodes: int,
    *,
    seed: int,
    rounding: bool = True,
    terminate_when_unhealthy: bool = False,
) -> list[float]:
    """The task return of ``episodes`` whole episodes of ``policy`` on ``env``.

    On ``make_env(env, maxconddiv=False, rounding=rounding,
    terminate_when_unhealthy=...)`` (the MuJoCo envs end an episode at a fall
    with it) seeded once with ``seed``; ``policy`` (``None``: uniform random
    actions) acts deterministically, under a forked torch RNG seeded with
    ``seed``. An episode runs until the env says done (the time limits: MountainCar 500
    steps, the others 1,000). The return sums
    :func:`~torchrl_maxconddiv.offline.dataset.task_reward`.

    On the grid worlds (``env_facts(env).grid_cells``: one start cell,
    deterministic moves) a policy's episodes are all the same: one is run and
    its return given ``episodes`` times. The random policy runs them all.
    """
    repeat = 1
    if policy is not None and env_facts(env).grid_cells:
        episodes, repeat = 1, episodes
    base = make_env(
        env,
        seed=None,
        rounding=rounding,
        maxconddiv=False,
        terminate_when_unhealthy=terminate_when_unhealthy,
    )
    returns = []
    try:
        with (
            torch.random.fork_rng(devices=[]),
            torch.no_grad(),
            set_exploration_type(ExplorationType.DETERMINISTIC),
        ):
            torch.manual_seed(seed)
            base.set_seed(seed)
            for _ in range(episodes):
                rollout = base.rollout(
                    100_000, policy, break_when_any_done=True, auto_reset=True
                )
                reward = task_reward(
                    env,
                    rollout.get(("next", "observation")),
                    rollout.get(("next", "reward")),
                )
                returns.append(float(reward.double().sum()))
    finally:
        base.close()
    return returns * repeat


def normalized(score: float, reference: Mapping[str, float] | None) -> float | None:
    """``(score - random) / (online - random)``; ``None`` without a reference,
    ``nan`` where the online score is no better than random's.

    Examples:
        >>> normalized(-300.0, {"online": -100.0, "random": -500.0})
        0.5
    """
    if not reference:
        return None
    span = reference["online"] - reference["random"]
    if not span > 0:
        return float("nan")
    return (score - reference["random"]) / span


def _evaluations_csv(rows: list[dict[str, float]]) -> str:
    lines = ["step,score,seconds"]
    lines += [f"{r['step']},{r['score']!r},{r['seconds']!r}" for r in rows]
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _without_path(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The settings that make a run: not the dataset's path (a moved folder
    is the same run), nor the reference scores (bookkeeping: a finished run
    is normalised again by another reference, see :func:`_renormalized`)."""
    return {k: v for k, v in settings.items() if k not in ("dataset", "reference")}


def _renormalized(
    metrics: dict[str, Any], reference: Mapping[str, float] | None
) -> dict[str, Any]:
    """``metrics`` of a finished run with its normalised scores for
    ``reference`` (the run may have been scored against another one, e.g. an
    online reference trained longer since); ``None``: as saved."""
    if reference is None:
        return metrics
    return {
        **metrics,
        "reference": dict(reference),
        "normalized_score": normalized(metrics["score"], reference),
        "best_normalized_score": normalized(metrics["best_score"], reference),
    }


def _differences(saved: Mapping[str, Any], settings: Mapping[str, Any]) -> list[str]:
    """The settings (``offline`` fields by name) that differ."""
    names = []
    for key in sorted(set(saved) | set(settings)):
        a, b = saved.get(key), settings.get(key)
        if key == "offline" and isinstance(a, dict) and isinstance(b, dict):
            names += [f for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)]
        elif a != b:
            names.append(key)
    return names


def run_offline(
    dataset: str | os.PathLike,
    config: OfflineConfig,
    out: str | os.PathLike,
    *,
    reference: Mapping[str, float] | None = None,
    progress: Callable[[str], None] | None = None,
    stop_after_steps: int | None = None,
) -> dict[str, Any] | None:
    """Trains ``config.algo`` on ``dataset`` into ``out``; returns ``metrics.json``.

    A folder holding an unfinished run of the same config and dataset resumes
    from its checkpoint; a finished one is read back (its normalised scores
    for ``reference``, whatever reference it was first scored against); one
    of other options is refused, finished or not (a ``config.json`` written
    before ``loss_function`` existed counts as the TD loss that code used).
    ``stop_after_steps`` stops after that many steps of this call, as if
    killed (for tests), and returns ``None``.

    Raises:
        ConfigError: a bad option (naming it).
        DatasetError: a missing or damaged dataset (naming its path).
        FileExistsError: ``out`` holds another run (naming what differs).
    """
    config.check()
    meta = read_metadata(dataset)
    rows = load_transitions(dataset)
    buffer = TensorDictReplayBuffer(
        storage=TensorStorage(rows), batch_size=config.batch_size
    )
    out = Path(out)
    settings = {
        "offline": dataclasses.asdict(config),
        "dataset": str(Path(dataset)),
        "dataset_files": meta["files"],
        "reference": dict(reference) if reference else None,
    }
    settings = json.loads(json.dumps(settings))
    if (out / "config.json").is_file():
        saved = json.loads((out / "config.json").read_text())
        offline = saved.get("offline")
        if isinstance(offline, dict) and "loss_function" not in offline:
            # written before the option: what that code used
            discrete = env_facts(meta["env"]).discrete
            offline["loss_function"] = legacy_loss_function(config.algo, discrete)
        # the dataset by its files' hashes, not its path: a moved or copied
        # run folder resumes
        differ = _differences(_without_path(saved), _without_path(settings))
        if differ:
            raise FileExistsError(
                f"{out} holds an offline run with other options or data "
                f"({', '.join(differ)}): remove it, or run with the same "
                "options to resume or read it."
            )
        if (out / "metrics.json").is_file():
            metrics = json.loads((out / "metrics.json").read_text())
            return _renormalized(metrics, reference)
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty and holds no offline run.")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", settings)

    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(
            meta, rows, buffer, config, out, reference, progress, stop_after_steps
        )
    finally:
        torch.set_num_threads(threads)


def _train(meta, rows, buffer, config, out, reference, progress, stop_after_steps):
    env_name = meta["env"]
    probe = make_env(env_name, seed=None, maxconddiv=False)
    action_spec = probe.action_spec_unbatched
    probe.close()
    loc, scale = observation_stats(rows.get("observation")[:])
    torch.manual_seed(config.seed)
    learner = build_learner(config, loc.numel(), action_spec, loc, scale)
    evaluations: list[dict[str, float]] = []
    seconds = 0.0
    checkpoint = out / _CHECKPOINT
    if checkpoint.is_file():
        state = torch.load(checkpoint, weights_only=False)
        learner.load_state_dict(state["learner"])
        evaluations, seconds = state["evaluations"], state["seconds"]
        torch.set_rng_state(state["rng"])
    every = config.evaluation_interval
    eval_seed = config.seed + EVAL_SEED_OFFSET
    rounding = bool(meta.get("rounding", True))
    # the explorer's env: a dataset collected with falls ending episodes is
    # evaluated so too (datasets written before this key: no termination)
    terminate = bool(meta.get("terminate_when_unhealthy", False))
    start, step = time.perf_counter(), learner.steps_done
    done_this_call = 0
    while step < config.steps:
        learner.step(buffer.sample())
        step, done_this_call = step + 1, done_this_call + 1
        if step % every == 0 or step == config.steps:
            returns = evaluate_return(
                env_name,
                learner.policy,
                config.eval_episodes,
                seed=eval_seed,
                rounding=rounding,
                terminate_when_unhealthy=terminate,
            )
            score = sum(returns) / len(returns)
            elapsed = seconds + time.perf_counter() - start
            evaluations.append({"step": step, "score": score, "seconds": elapsed})
            _write_text(out / "evaluations.csv", _evaluations_csv(evaluations))
            if progress is not None:
                progress(f"{config.algo} step {step}/{config.steps}: score {score:.4g}")
        if step == config.steps or (
            config.checkpoint_every and step % config.checkpoint_every == 0
        ):
            (out / "checkpoints").mkdir(exist_ok=True)
            state = {
                "learner": learner.state_dict(),
                "evaluations": evaluations,
                "seconds": seconds + time.perf_counter() - start,
                "rng": torch.get_rng_state(),
            }
            atomic_torch_save(state, checkpoint)
        if stop_after_steps is not None and done_this_call >= stop_after_steps:
            if step < config.steps:
                return None
    seconds += time.perf_counter() - start
    scores = [e["score"] for e in evaluations]
    best = max(scores)
    metrics = {
        "env": env_name,
        "method": meta.get("method"),
        "dataset_seed": meta.get("seed"),
        "dataset_frames": meta.get("transitions"),
        "algo": config.algo,
        "steps": config.steps,
        "eval_every": every,
        "eval_episodes": config.eval_episodes,
        "score": scores[-1],
        "best_score": best,
        "best_step": evaluations[scores.index(best)]["step"],
        "reference": dict(reference) if reference else None,
        "normalized_score": normalized(scores[-1], reference),
        "best_normalized_score": normalized(best, reference),
        "train_seconds": round(seconds, 3),
    }
    atomic_torch_save(
        {"policy": learner.policy.state_dict()}, out / "checkpoints" / "policy.pt"
    )
    write_json(out / "metrics.json", metrics)  # last: the run is finished
    with contextlib.suppress(FileNotFoundError):
        (out / _CHECKPOINT).unlink()
    return metrics
