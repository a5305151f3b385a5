"""``maxconddiv collect``: an explorer's every transition, as a dataset.

Two ways to collect (ExORL's protocol, as the paper's Appendix C.5 does it):

- :func:`collect` trains the explorer (``method``'s intrinsic reward with the
  env's trainer, :func:`~torchrl_maxconddiv.trainers.train`) and keeps every
  batch its collector gathers, the task reward recorded beside the intrinsic
  one the agent learns from;
- :func:`collect_with_policy` runs a trained run's policy (``--policy RUN``).

While it runs, the collection lives in ``<out>.partial/``: the explorer's run
folder ``run/``, one memory-mapped chunk per batch in ``batches/`` and, for
the mixture methods (MSEE, MaxRényi), one per density rollout in
``rollouts/`` (those steps count in the explorer's budget: the dataset holds
every step it took). Killed, it resumes from the run's last checkpoint (call
it again): the chunks after the checkpoint's frame count are dropped and
collected again, a repeated density rollout rewrites its chunk, so the
dataset is the one an uninterrupted collection writes. The dataset is assembled in
``<out>.partial/dataset/`` and renamed to ``out`` in one step
(:func:`~torchrl_maxconddiv.offline.dataset.publish`).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from torchrl_maxconddiv.offline.dataset import (
    KEYS,
    DatasetError,
    code_version,
    episode_ids,
    publish,
    read_metadata,
    transitions_of,
    write_dataset,
)
from torchrl_maxconddiv.trainers import (
    ConfigError,
    RunFolder,
    config_from_dict,
    default_config,
    load_policy,
    train,
)
from torchrl_maxconddiv.trainers.resume import seed_everything
from torchrl_maxconddiv.trainers.train_env import make_train_env, random_policy

__all__ = ["collect", "collect_with_policy", "work_folder"]

_CHUNK = "frames_"
_ROLLOUT = "rollout_"
#: What ``("next", "reward")`` of a dataset holds, in its metadata.
REWARD_NOTE = (
    "the task reward: the env's own reward; maze and open_grid: 1 on the goal "
    "cell (19, 19), else 0"
)


def work_folder(out: str | os.PathLike) -> Path:
    """Where a collection into ``out`` lives until it is finished."""
    out = Path(out)
    return out.with_name(out.name + ".partial")


def _chunks(folder: Path) -> list[tuple[int, Path]]:
    if not folder.is_dir():
        return []
    found = []
    for path in folder.iterdir():
        if path.name.startswith(_CHUNK) and path.is_dir():
            found.append((int(path.name[len(_CHUNK) :]), path))
    return sorted(found)


def _publish(rows: TensorDictBase, tmp: Path, final: Path) -> None:
    """Write ``rows`` as the memory-mapped chunk ``final`` atomically: into
    ``tmp`` first, then one rename; a stale ``tmp`` or ``final`` (a run killed
    or repeated) is dropped first."""
    for old in (tmp, final):
        if old.exists():
            shutil.rmtree(old)
    rows.memmap(tmp)
    os.replace(tmp, final)


class _ChunkWriter:
    """The ``on_batch`` hook: one memory-mapped chunk per batch, atomically.

    On its first call of a session it drops the chunks from that batch on
    (left by a run killed after its last checkpoint).
    """

    def __init__(self, folder: Path, env: str) -> None:
        self.folder = folder
        self.env = env
        self.first = True
        folder.mkdir(parents=True, exist_ok=True)

    def __call__(self, batch: TensorDictBase, frames: int) -> None:
        if self.first:
            self.first = False
            for count, path in _chunks(self.folder):
                if count >= frames:
                    shutil.rmtree(path)
        _publish(
            transitions_of(batch, self.env),
            self.folder / f".tmp-{frames:012d}",
            self.folder / f"{_CHUNK}{frames:012d}",
        )


class _RolloutWriter:
    """The ``on_rollout`` hook: a density rollout ``index`` as the chunk
    ``rollout_<index>``, its rows numbered after the ``num_envs`` training
    sub-envs (``env_index`` ``num_envs + index``), atomically; a repeated
    rollout (a resumed run) replaces its chunk."""

    def __init__(self, folder: Path, env: str, num_envs: int) -> None:
        self.folder = folder
        self.env = env
        self.num_envs = num_envs
        folder.mkdir(parents=True, exist_ok=True)

    def __call__(self, index: int, data: TensorDictBase) -> None:
        rows = transitions_of(
            data.reshape(1, -1),
            self.env,
            ("next", "reward"),
            first_env_index=self.num_envs + index,
        )
        _publish(
            rows,
            self.folder / f".tmp-{index:04d}",
            self.folder / f"{_ROLLOUT}{index:04d}",
        )


def _rollouts(folder: Path, frames: int) -> list[Path]:
    """The density rollouts' chunks, in order; they must be numbered 0, 1,
    ... without a gap and hold ``frames`` rows together."""
    found = []
    if folder.is_dir():
        found = sorted(p for p in folder.iterdir() if p.name.startswith(_ROLLOUT))
    names = [f"{_ROLLOUT}{i:04d}" for i in range(len(found))]
    if [p.name for p in found] != names:
        raise DatasetError(f"{folder}: rollouts {[p.name for p in found]} have a gap.")
    total = sum(TensorDict.load_memmap(p).shape[0] for p in found)
    if total != frames:
        raise DatasetError(f"{folder}: the rollouts hold {total} frames, not {frames}.")
    return found


def _assemble(
    chunks: list[tuple[int, Path]],
    frames: int,
    data: Path,
    rollouts: list[Path] = (),
) -> None:
    """Writes the chunks' rows into ``data``, episode after episode.

    The rows of each episode keep their time order (a stable sort by
    episode id); the batches' chunks must add up to ``frames`` without a
    gap; the ``rollouts``' rows (their own sub-envs) come after them.
    """
    parts = [TensorDict.load_memmap(path) for _, path in chunks]
    total = 0
    for (count, path), part in zip(chunks, parts, strict=True):
        total += part.shape[0]
        if count != total:
            raise DatasetError(f"{path}: ends at {total} frames, not {count}.")
    if total != frames:
        raise DatasetError(f"{data}: the batches hold {total} frames, not {frames}.")
    parts += [TensorDict.load_memmap(path) for path in rollouts]
    total += sum(part.shape[0] for part in parts[len(chunks) :])
    episode = episode_ids(
        torch.cat([part.get("env_index") for part in parts]),
        torch.cat([part.get(("next", "done")) for part in parts]),
    )
    order = torch.sort(episode, stable=True).indices
    position = torch.empty_like(order)
    position[order] = torch.arange(order.numel())
    out = parts[0][:1].select(*KEYS).expand(total).memmap_like(data)
    start = 0
    for part in parts:
        stop = start + part.shape[0]
        rows = part.select(*KEYS).to_tensordict()
        rows.set("episode", episode[start:stop])
        out[position[start:stop]] = rows
        start = stop


def _info(config, source: str, frames: int, **extra: Any) -> dict[str, Any]:
    return {
        "env": config.env,
        "method": config.method,
        "seed": config.seed,
        "frames": frames,
        "source": source,
        **extra,
        "reward": REWARD_NOTE,
        "rounding": config.rounding,
        "terminate_when_unhealthy": config.terminate_when_unhealthy,
        "num_envs": config.num_envs,
        "explorer_config": config.to_dict(),
        **code_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _check_out(out: Path) -> None:
    if out.exists():
        try:
            read_metadata(out)
        except DatasetError:
            raise FileExistsError(f"{out} exists and is not a dataset.") from None
        raise FileExistsError(f"{out} holds a dataset already.")


def collect(
    env: str,
    method: str,
    frames: int,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    options: Mapping[str, Any] | None = None,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Trains ``method``'s explorer on ``env``, keeping every transition.

    The explorer is the package's (``default_config(env, method, frames=...,
    seed=..., **options)``: DQN on the discrete envs, PPO on MuJoCo, or the
    random baseline), trained as ``maxconddiv train`` trains it; its run
    folder ends up in ``out/explorer``. Called again after an interruption,
    it resumes (see the module docstring). ``stop_after_batches`` stops
    after that many batches of this call, as if killed (for tests).

    Returns:
        the dataset's metadata, or ``None`` when stopped.

    Raises:
        ConfigError: a bad option (naming it).
        FileExistsError: ``out`` exists; or the work folder holds a
            collection with other options.
    """
    out = Path(out)
    _check_out(out)
    config = default_config(
        env, method, frames=frames, seed=seed, **dict(options or {})
    )
    config.check()
    if not config.observe_position:
        raise ConfigError(
            "observe_position",
            "false: a dataset keeps the full observation (its task reward and "
            "grid read the position).",
        )
    work = work_folder(out)
    stage = work / "dataset"
    if (stage / "metadata.json").is_file():  # killed between assembly and rename
        os.replace(stage, out)
        return read_metadata(out)
    run = RunFolder(work / "run")
    resume = (
        run.latest_checkpoint() is not None and (run.path / "config.json").is_file()
    )
    if resume and config_from_dict(run.read_config()) != config:
        raise FileExistsError(
            f"{work} holds a collection with other options: remove it, or "
            "collect with the same options."
        )
    if not resume and work.exists():
        shutil.rmtree(work)  # nothing to resume from: start again
    writer = _ChunkWriter(work / "batches", config.env)
    if not run.is_finished():
        metrics = train(
            config,
            run.path,
            resume=resume,
            stop_after_batches=stop_after_batches,
            on_batch=writer,
            on_rollout=_RolloutWriter(work / "rollouts", config.env, config.num_envs),
        )
        if metrics is None:
            return None
    metrics = run.read_metrics()
    density = metrics.get("density_frames", 0)
    rollouts = _rollouts(work / "rollouts", density)
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    _assemble(
        _chunks(work / "batches"), metrics["frames"] - density, stage / "data", rollouts
    )
    info = _info(config, "train", metrics["frames"], density_frames=density)
    publish(stage, out, info, explorer=run.path)
    shutil.rmtree(work)
    return read_metadata(out)


def collect_with_policy(
    policy_run: str | os.PathLike,
    frames: int,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    frames_per_batch: int = 1_000,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Runs the policy of a run folder (its latest checkpoint) for ``frames``.

    On the run's training env (its sub-envs, rounding and observation
    scaling; the intrinsic reward is computed and left unused), seeded with
    ``seed``, actions sampled as in training (DQN: epsilon-greedy at the
    saved epsilon). Not resumable: an interrupted call starts again; the
    dataset is still written atomically.
    """
    out = Path(out)
    _check_out(out)
    if frames < 1:
        raise ConfigError("frames", f"must be an integer >= 1, got {frames!r}.")
    if not (Path(policy_run) / "config.json").is_file():
        raise ConfigError("policy", f"{policy_run} is not a run folder.")
    config, policy = load_policy(policy_run)
    config = dataclasses.replace(config, frames=frames, seed=seed)
    seed_everything(seed)
    env = make_train_env(config)
    per_batch = max(
        config.num_envs, frames_per_batch // config.num_envs * config.num_envs
    )
    collector = Collector(
        env,
        random_policy(env) if policy is None else policy,
        frames_per_batch=min(
            per_batch, -(-frames // config.num_envs) * config.num_envs
        ),
        total_frames=frames,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    parts = []
    with torch.no_grad():
        for batch in collector:
            parts.append(transitions_of(batch, config.env))
            if progress is not None:
                progress(f"collected {sum(p.shape[0] for p in parts)} frames")
    collector.shutdown()
    rows = torch.cat(parts)
    rows.set("episode", episode_ids(rows.get("env_index"), rows.get(("next", "done"))))
    order = torch.sort(rows.get("episode"), stable=True).indices
    info = _info(config, "policy", rows.shape[0], policy_run=str(policy_run))
    write_dataset(out, rows[order], info)
    return read_metadata(out)
