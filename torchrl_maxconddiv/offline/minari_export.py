"""A dataset of :mod:`~torchrl_maxconddiv.offline.dataset` as a Minari dataset.

Minari (the Farama Foundation's format for offline RL data, which TorchRL's
:class:`~torchrl.data.datasets.MinariExperienceReplay` and d3rlpy read) stores a
dataset as episodes: ``T + 1`` observations, ``T`` actions, rewards,
terminations and truncations each. :func:`export_minari` groups the rows by
``episode`` (each episode's rows in time order, each next observation the
following observation: checked), writes them with Minari's own writer
(``minari.create_dataset_from_buffers``, HDF5, which TorchRL's loader reads)
and adds the dataset's ``metadata.json`` (method, env, seed, frames, code
version...) to Minari's metadata as ``"maxconddiv"`` (a JSON string).

What changes on the way:

- discrete actions (one-hot here) become their index, as Minari's
  ``Discrete`` action space holds them;
- the flags are the stored ones: the last episode of each sub-env is usually
  partial and ends with neither a termination nor a truncation;
- Minari's own ``"done"`` is ``terminated or truncated``, equal to the
  stored ``done``; ``"step"`` and ``"episode"`` are Minari's episode
  structure.

The Minari dataset is written to a staging root and renamed into
``root/<dataset_id>`` in one step (never half). Needs the ``offline`` extra
(``minari`` with ``h5py``; no jax: the episodes are handed to Minari whole).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_maxconddiv.envs import env_facts, make_env
from torchrl_maxconddiv.offline.dataset import (
    DatasetError,
    load_transitions,
    read_metadata,
)

__all__ = ["default_dataset_id", "episodes_of", "export_minari"]


def default_dataset_id(meta: dict[str, Any]) -> str:
    """``<env>-<method>-seed<seed>-v0`` (``policy`` for a trained policy's data)."""
    method = meta.get("method") or "policy"
    return f"{meta['env']}-{method}-seed{meta.get('seed', 0)}-v0"


def episodes_of(rows, discrete: bool) -> list[dict[str, np.ndarray]]:
    """The rows as Minari episodes, in episode order: per episode
    ``observations`` ``[T + 1, ...]``, ``actions`` ``[T, ...]`` (indices if
    ``discrete``), ``rewards``, ``terminations``, ``truncations`` ``[T]``.

    Raises :class:`DatasetError` where an episode's rows are not one
    trajectory (steps not consecutive, or a next observation that is not the
    following observation).
    """
    episode = rows.get("episode")
    order = torch.sort(episode, stable=True).indices
    episode, step = episode[order], rows.get("step")[order]
    obs, next_obs = rows.get("observation")[order], rows.get(("next", "observation"))
    next_obs = next_obs[order]
    action = rows.get("action")[order]
    if discrete:
        action = action.argmax(-1)
    nxt = {
        k: rows.get(("next", k))[order] for k in ("reward", "terminated", "truncated")
    }
    bounds = torch.unique_consecutive(episode, return_counts=True)[1].cumsum(0)
    out, lo = [], 0
    for hi in bounds.tolist():
        ids = episode[lo]
        if not torch.equal(step[lo:hi], step[lo] + torch.arange(hi - lo)):
            raise DatasetError(f"episode {int(ids)}: its steps are not consecutive.")
        if not torch.equal(next_obs[lo : hi - 1], obs[lo + 1 : hi]):
            raise DatasetError(
                f"episode {int(ids)}: a next observation is not the following "
                "observation."
            )
        out.append(
            {
                "observations": torch.cat([obs[lo:hi], next_obs[hi - 1 : hi]]).numpy(),
                "actions": action[lo:hi].numpy(),
                "rewards": nxt["reward"][lo:hi].reshape(-1).numpy(),
                "terminations": nxt["terminated"][lo:hi].reshape(-1).numpy(),
                "truncations": nxt["truncated"][lo:hi].reshape(-1).numpy(),
            }
        )
        lo = hi
    return out


def _spaces(meta: dict[str, Any], rows):
    import gymnasium as gym

    obs = rows.get("observation")
    observation_space = gym.spaces.Box(
        -np.inf, np.inf, tuple(obs.shape[1:]), dtype=obs[:0].numpy().dtype
    )
    if env_facts(meta["env"]).discrete:
        return observation_space, gym.spaces.Discrete(rows.get("action").shape[-1])
    spec = make_env(meta["env"], maxconddiv=False).action_spec.space
    low, high = spec.low.numpy(), spec.high.numpy()
    return observation_space, gym.spaces.Box(low, high, dtype=low.dtype)


@contextlib.contextmanager
def _datasets_path(root: Path):
    """Minari's dataset root (``MINARI_DATASETS_PATH``) set to ``root``."""
    saved = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if saved is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved


def export_minari(
    folder: str | os.PathLike,
    root: str | os.PathLike,
    *,
    dataset_id: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes the dataset at ``folder`` as the Minari dataset ``dataset_id``.

    Args:
        folder (path): a dataset of :func:`~torchrl_maxconddiv.offline.collect`.
        root (path): the Minari datasets root (what ``MINARI_DATASETS_PATH``
            names when reading it back); the dataset goes to
            ``root/<dataset_id>``.

    Keyword Args:
        dataset_id (str, optional): Minari's id, ``name-v<version>``. Defaults
            to :func:`default_dataset_id` (``hopper-maxconddiv-seed0-v0``).
        overwrite (bool, optional): replace an existing ``root/<dataset_id>``.
            Defaults to ``False`` (a :class:`FileExistsError` naming it).

    Returns:
        the Minari dataset's folder. Read it back with
        ``minari.load_dataset(dataset_id)`` under ``MINARI_DATASETS_PATH=root``,
        or ``MinariExperienceReplay(dataset_id, batch_size,
        load_from_local_minari=True)`` likewise.
    """
    try:
        from minari.data_collector.episode_buffer import EpisodeBuffer
        from minari.utils import create_dataset_from_buffers
    except ImportError:
        raise ImportError(
            "export_minari needs minari with h5py: pip install "
            "'torchrl-maxconddiv[offline]'."
        ) from None
    meta = read_metadata(folder)
    rows = load_transitions(folder)
    dataset_id = dataset_id or default_dataset_id(meta)
    root = Path(root)
    target = root / dataset_id
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target}: a Minari dataset is there (overwrite=True).")
    observation_space, action_space = _spaces(meta, rows)
    episodes = episodes_of(rows, env_facts(meta["env"]).discrete)
    buffers = [EpisodeBuffer(id=i, **episode) for i, episode in enumerate(episodes)]
    root.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".minari-export-", dir=root))
    try:
        with _datasets_path(stage):
            dataset = create_dataset_from_buffers(
                dataset_id,
                buffers,
                observation_space=observation_space,
                action_space=action_space,
                algorithm_name=meta.get("method") or "policy",
                description=(
                    f"torchrl-maxconddiv exploration data: {meta['env']} "
                    f"({env_facts(meta['env']).env_id} through the package's "
                    "make_env), explorer "
                    f"{meta.get('method') or 'a trained policy'}, seed "
                    f"{meta.get('seed')}; rewards are the task reward."
                ),
                data_format="hdf5",
            )
            keep = {k: v for k, v in meta.items() if k not in ("files", "keys")}
            dataset.storage.update_metadata({"maxconddiv": json.dumps(keep)})
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage / dataset_id, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return target
