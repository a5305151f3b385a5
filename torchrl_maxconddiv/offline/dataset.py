"""Exploration datasets: every transition an explorer collected, on disk.

A dataset is a folder::

    DIR/metadata.json   what it is (env, method, seed, frames, code version,
                        the files' sizes and SHA-256 digests)
    DIR/data/           a memory-mapped TensorDict (``TensorDict.memmap``),
                        one row per transition
    DIR/explorer/       the explorer's run folder, when it trained while
                        collecting (config, checkpoints, logs, metrics)

The rows of ``data/`` (:data:`KEYS`) are ``observation``, ``action`` (as the
env takes it: one-hot for the discrete envs), ``("next", "observation")``,
``("next", "reward")`` (the *task* reward, :func:`task_reward`; never the
intrinsic reward the explorer trained on), ``("next", "terminated")``,
``("next", "truncated")``, ``("next", "done")``, ``episode`` (the collector's
trajectory id) and ``step`` (the step of the episode, from 0). Episodes are
contiguous and in time order; the last episode of each sub-env is usually
partial (it ends with ``done`` False).

:func:`load_dataset` reads it back as a TorchRL
:class:`~torchrl.data.TensorDictReplayBuffer` over a
:class:`~torchrl.data.TensorStorage` of the memory-mapped data (nothing is
copied into memory); :func:`load_transitions` gives the TensorDict itself.
A missing or damaged dataset raises :class:`DatasetError`, one line naming
the path. ``docs/offline.md`` says why this and not Minari is the primary
format.

Examples:
    >>> import tempfile
    >>> from tensordict import TensorDict
    >>> rows = TensorDict(
    ...     {
    ...         "observation": torch.zeros(3, 2),
    ...         "action": torch.ones(3, 1),
    ...         "episode": torch.zeros(3, dtype=torch.int64),
    ...         "step": torch.arange(3),
    ...         "next": {
    ...             "observation": torch.ones(3, 2),
    ...             "reward": torch.ones(3, 1),
    ...             "terminated": torch.zeros(3, 1, dtype=torch.bool),
    ...             "truncated": torch.zeros(3, 1, dtype=torch.bool),
    ...             "done": torch.zeros(3, 1, dtype=torch.bool),
    ...         },
    ...     },
    ...     [3],
    ... )
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     _ = write_dataset(folder + "/ds", rows, {"env": "hopper"})
    ...     buffer = load_dataset(folder + "/ds")
    ...     len(buffer), read_metadata(folder + "/ds")["transitions"]
    (3, 3)
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
import torchrl
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.envs.maze import GOAL, LAYOUT_WALLS, START, shortest_path_length
from torchrl_maxconddiv.trainers.run_folder import write_json

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "KEYS",
    "DatasetError",
    "code_version",
    "episode_ids",
    "goal_transitions",
    "load_dataset",
    "load_transitions",
    "optimal_task_return",
    "publish",
    "read_metadata",
    "staging_folder",
    "task_reward",
    "transitions_of",
    "write_dataset",
]

#: The ``format`` entry of ``metadata.json``.
FORMAT = "torchrl-maxconddiv-dataset"
#: Bumped when the layout changes.
FORMAT_VERSION = 1
#: The keys of every row of ``data/``.
KEYS: tuple[str | tuple[str, str], ...] = (
    "observation",
    "action",
    "episode",
    "step",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
)
_DATA = "data"
_METADATA = "metadata.json"


class DatasetError(RuntimeError):
    """A dataset folder that is missing, incomplete or damaged (one line)."""


# ---------------------------------------------------------------- the reward
def task_reward(
    env: str, next_observation: torch.Tensor, env_reward: torch.Tensor
) -> torch.Tensor:
    """The task reward of a transition: what the offline agents learn from.

    The env's own reward (MountainCar's -1 per step, MuJoCo's forward reward),
    except on the grid worlds, whose env is reward-free: there the paper's
    task of Table 4 ("starting at (0, 0) and reaching (19, 19)") gives 1 for
    every step that ends on the goal cell :data:`~torchrl_maxconddiv.envs.GOAL`
    and 0 otherwise. ``[..., 1]`` float32, like ``env_reward``.

    Examples:
        >>> obs = torch.tensor([[19.0, 19.0], [0.0, 19.0]])
        >>> task_reward("maze", obs, torch.zeros(2, 1)).squeeze(-1)
        tensor([1., 0.])
        >>> task_reward("mountaincar", obs, -torch.ones(2, 1)).squeeze(-1)
        tensor([-1., -1.])
    """
    if env_facts(env).grid_cells:
        goal = torch.tensor(GOAL, dtype=next_observation.dtype)
        at_goal = (next_observation == goal).all(-1, keepdim=True)
        return at_goal.to(torch.float32)
    return env_reward.to(torch.float32)


def optimal_task_return(env: str) -> float | None:
    """The best task return of one evaluation episode on a grid world, exactly;
    ``None`` on the other envs (no closed form).

    The task reward counts the steps that end on the goal, an episode lasts
    the env's time limit ``H`` (1,000) and the goal is a dead end where a move
    into the border leaves the agent in place, so the best policy walks a
    shortest path (``L`` moves,
    :func:`~torchrl_maxconddiv.envs.maze.shortest_path_length`) and stays:
    ``H - L + 1``.

    Examples:
        >>> optimal_task_return("open_grid")  # 1000 - 38 + 1
        963.0
        >>> optimal_task_return("mountaincar") is None
        True
    """
    facts = env_facts(env)
    if not facts.grid_cells:
        return None
    horizon = gym.spec(facts.env_id).max_episode_steps
    length = shortest_path_length(LAYOUT_WALLS[facts.layout], START, GOAL)
    return float(horizon - length + 1)


def transitions_of(
    batch: TensorDictBase,
    env: str,
    reward_key: Any = ("next", "extrinsic_reward"),
    *,
    first_env_index: int = 0,
) -> TensorDict:
    """The rows of :data:`KEYS` of a collected batch, flattened (a copy).

    ``batch`` is a collector's ``[num_envs, T]`` batch of the run's training
    env (:func:`~torchrl_maxconddiv.trainers.train_env.make_train_env`), whose
    env reward is ``reward_key``; the rows come sub-env by sub-env, with their
    sub-env in ``"env_index"`` (from ``first_env_index``: a mixture method's
    density rollouts, ``[1, T]`` with ``reward_key=("next", "reward")``, are
    numbered after the training sub-envs). ``"episode"`` numbers the episodes
    of this batch alone (:func:`episode_ids`); a collection renumbers them
    over all its batches.
    """
    flat = batch.reshape(-1)
    nxt = flat.get("next")
    env_index = torch.arange(batch.shape[0]).unsqueeze(-1).expand(batch.shape[:2])
    env_index = env_index + first_env_index
    return TensorDict(
        {
            "observation": flat.get("observation").clone(),
            "action": flat.get("action").clone(),
            "env_index": env_index.reshape(-1).clone(),
            "episode": episode_ids(env_index.reshape(-1), nxt.get("done")),
            "step": flat.get("step_count").squeeze(-1).clone(),
            "next": {
                "observation": nxt.get("observation").clone(),
                "reward": task_reward(
                    env, nxt.get("observation"), flat.get(reward_key)
                ).clone(),
                "terminated": nxt.get("terminated").clone(),
                "truncated": nxt.get("truncated").clone(),
                "done": nxt.get("done").clone(),
            },
        },
        batch_size=flat.batch_size,
    )


def episode_ids(env_index: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    """Episode numbers of rows in collection order (each sub-env's in time order).

    A sub-env's episode ends at its row with ``done``; the numbers go sub-env
    by sub-env, episode by episode, from 0. (The collector's own trajectory
    ids are not used: they are not restored when a run resumes.)

    Examples:
        >>> env = torch.tensor([0, 1, 0, 1, 0])
        >>> done = torch.tensor([[True], [False], [False], [False], [False]])
        >>> episode_ids(env, done).tolist()
        [0, 2, 1, 2, 1]
    """
    done = done.reshape(env_index.shape).long()
    count = torch.empty_like(env_index)
    for e in torch.unique(env_index):
        rows = env_index == e
        ends = done[rows]
        count[rows] = torch.cumsum(ends, 0) - ends
    key = env_index * (env_index.numel() + 1) + count
    return torch.unique(key, return_inverse=True)[1]


# ----------------------------------------------------------------- versions
def code_version() -> dict[str, str | None]:
    """The package's version, its git commit (``None`` outside a checkout; a
    ``+dirty`` suffix when tracked files differ from it) and TorchRL's."""
    try:
        version = importlib_metadata.version("torchrl-maxconddiv")
    except importlib_metadata.PackageNotFoundError:
        version = None
    root = Path(__file__).resolve().parents[2]
    commit = None
    try:
        commit = _git(root, "rev-parse", "HEAD")
        if commit and _git(root, "status", "--porcelain", "--untracked-files=no"):
            commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "package_version": version,
        "git_commit": commit or None,
        "torchrl_version": torchrl.__version__,
    }


def _git(root: Path, *args: str) -> str:
    done = subprocess.run(
        ["git", "-C", str(root), *args],
        capture_output=True,
        text=True,
        timeout=10,
        check=True,
    )
    return done.stdout.strip()


# ------------------------------------------------------------------ writing
def _files(folder: Path) -> dict[str, dict[str, Any]]:
    """Size and SHA-256 of every file under ``folder``, by relative path."""
    out = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
        out[path.relative_to(folder).as_posix()] = {
            "bytes": path.stat().st_size,
            "sha256": digest.hexdigest(),
        }
    return out


def staging_folder(folder: str | os.PathLike) -> Path:
    """The empty folder a dataset is built in before :func:`publish` renames it
    to ``folder`` (``.<name>.tmp`` beside it; an older one is removed)."""
    folder = Path(folder)
    if folder.exists():
        raise FileExistsError(f"{folder} exists already.")
    stage = folder.with_name(f".{folder.name}.tmp")
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    return stage


def publish(
    stage: Path,
    folder: str | os.PathLike,
    info: Mapping[str, Any],
    *,
    explorer: str | os.PathLike | None = None,
) -> Path:
    """Completes the dataset built in ``stage/data`` and renames it to ``folder``.

    Moves the explorer's run folder in, writes ``metadata.json`` (``info``, the
    counts, :func:`goal_transitions` where ``info`` names an env with a goal,
    the files' sizes and digests) last, then renames ``stage`` to ``folder``
    in one step: ``folder`` is the whole dataset or does not exist.
    """
    folder = Path(folder)
    rows = TensorDict.load_memmap(stage / _DATA)
    if explorer is not None:
        shutil.move(str(explorer), stage / "explorer")
    env = info.get("env")
    goals = _count_goals(env, rows) if env is not None and _has_goal(env) else None
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **dict(info),
        "transitions": rows.shape[0],
        "episodes": int(torch.unique(rows.get("episode")).numel()),
        **({} if goals is None else {"goal_transitions": goals}),
        "keys": [k if isinstance(k, str) else list(k) for k in KEYS],
        "files": _files(stage / _DATA),
    }
    write_json(stage / _METADATA, metadata)
    os.replace(stage, folder)
    return folder


def write_dataset(
    folder: str | os.PathLike,
    rows: TensorDictBase,
    info: Mapping[str, Any],
    *,
    explorer: str | os.PathLike | None = None,
) -> Path:
    """Writes ``rows`` (with :data:`KEYS`, one batch dim) and ``info`` as a
    dataset, atomically (:func:`staging_folder`, then :func:`publish`).

    ``folder`` must not exist yet.
    """
    missing = [k for k in KEYS if k not in rows.keys(True)]
    if missing or rows.batch_dims != 1:
        raise ValueError(f"rows need the keys {KEYS} in one dim; missing {missing}.")
    stage = staging_folder(folder)
    try:
        rows.select(*KEYS).memmap(stage / _DATA)
        return publish(stage, folder, info, explorer=explorer)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)


# ------------------------------------------------------------------ reading
def goal_transitions(folder: str | os.PathLike) -> int | None:
    """How many of a dataset's transitions reach the task's goal: on the grid
    worlds those that end on the goal cell (task reward 1), on MountainCar
    those that end the episode at the flag (``terminated``); ``None`` on the
    MuJoCo envs, which have no goal. An offline learner cannot learn a goal
    its data never reaches: 0 here explains a score of 0.

    Read from ``metadata.json`` where the dataset recorded it (those written
    since the count was added), else counted in the data; ``None`` on MuJoCo
    without reading the data: a folder that kept its ``metadata.json`` alone
    (a ``results/`` copy) still answers.
    """
    meta = read_metadata(folder)
    if "goal_transitions" in meta:
        return int(meta["goal_transitions"])
    if not _has_goal(meta["env"]):
        return None
    return _count_goals(meta["env"], load_transitions(folder, verify=False))


def _has_goal(env: str) -> bool:
    facts = env_facts(env)
    return bool(facts.grid_cells) or facts.task == "flag_rate"


def _count_goals(env: str, rows: TensorDictBase) -> int:
    """The goal transitions of ``rows`` of an env with a goal (:func:`_has_goal`)."""
    if env_facts(env).grid_cells:
        return int((rows.get(("next", "reward")) > 0).sum())
    return int(rows.get(("next", "terminated")).sum())


def read_metadata(folder: str | os.PathLike) -> dict[str, Any]:
    """The dataset's ``metadata.json``; :class:`DatasetError` if it has none."""
    folder = Path(folder)
    path = folder / _METADATA
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no dataset there (no such folder).")
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{folder}: not a dataset (no {_METADATA}).") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable ({_first_line(exc)}).") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} metadata file.")
    if data.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format version {data.get('format_version')}; this package "
            f"reads version {FORMAT_VERSION}."
        )
    return data


def load_transitions(folder: str | os.PathLike, *, verify: bool = True) -> TensorDict:
    """The dataset's rows, a memory-mapped ``TensorDict`` of :data:`KEYS`.

    Checks the files against ``metadata.json`` (their sizes; with ``verify``
    also their SHA-256) and the rows' keys and count; raises
    :class:`DatasetError` naming the path otherwise.
    """
    folder = Path(folder)
    meta = read_metadata(folder)
    data = folder / _DATA
    expected = meta.get("files", {})
    for name, facts in expected.items():
        path = data / name
        if not path.is_file():
            raise DatasetError(f"{path}: missing from the dataset.")
        if path.stat().st_size != facts["bytes"]:
            raise DatasetError(
                f"{path}: {path.stat().st_size} bytes, the dataset wrote "
                f"{facts['bytes']} (truncated or damaged)."
            )
    if verify:
        for name, facts in _files(data).items():
            if name in expected and facts["sha256"] != expected[name]["sha256"]:
                raise DatasetError(f"{data / name}: damaged (SHA-256 differs).")
    try:
        rows = TensorDict.load_memmap(data)
    except Exception as exc:  # json, shape and mmap errors of tensordict
        raise DatasetError(f"{data}: unreadable ({_first_line(exc)}).") from None
    missing = [k for k in KEYS if k not in rows.keys(True)]
    if missing:
        raise DatasetError(f"{data}: keys {missing} are missing.")
    if rows.batch_dims != 1 or rows.shape[0] != meta["transitions"]:
        raise DatasetError(
            f"{data}: {tuple(rows.shape)} rows, metadata.json says "
            f"{meta['transitions']}."
        )
    return rows


def load_dataset(
    folder: str | os.PathLike,
    *,
    batch_size: int | None = None,
    verify: bool = True,
) -> TensorDictReplayBuffer:
    """The dataset as a TorchRL replay buffer (uniform sampling, no copy).

    A :class:`~torchrl.data.TensorDictReplayBuffer` over a
    :class:`~torchrl.data.TensorStorage` of :func:`load_transitions`;
    ``buffer.sample()`` draws ``batch_size`` rows. Raises
    :class:`DatasetError` (one line naming the path) for a missing or damaged
    dataset.
    """
    rows = load_transitions(folder, verify=verify)
    return TensorDictReplayBuffer(storage=TensorStorage(rows), batch_size=batch_size)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
