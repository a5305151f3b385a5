"""The run folder: ``config.json``, checkpoints, logs, figures, ``metrics.json``.

Every file is written atomically (:func:`atomic_write`: a temporary file beside
it, then one rename), so a killed run never leaves half a file behind; a
checkpoint that is damaged anyway (a full disk, a copy cut short) is skipped on
resume for the newest one that loads (:meth:`RunFolder.load_latest_checkpoint`).
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_VERSION",
    "EVAL_STATES",
    "CheckpointError",
    "CheckpointVersionError",
    "RunFolder",
    "atomic_torch_save",
    "atomic_write",
    "load_checkpoint",
    "load_episodes",
    "save_episodes",
    "write_json",
]

#: Bumped when the layout of a checkpoint changes.
CHECKPOINT_VERSION = 1
#: The final evaluation's states, in the run folder (see :func:`save_episodes`).
EVAL_STATES = "evaluation_states.npz"


class CheckpointVersionError(RuntimeError):
    """A checkpoint of another :data:`CHECKPOINT_VERSION`: refused."""


class CheckpointError(RuntimeError):
    """No checkpoint of a run could be read (each was truncated or corrupt)."""


# ------------------------------------------------------------ atomic writes
def atomic_write(path: str | os.PathLike, write: Callable[[str], Any]) -> Path:
    """Calls ``write(tmp)`` on a temporary file beside ``path``, then renames it.

    The one way files of a run are written: readers see the old file or the
    whole new one, never a part. The temporary file is removed on failure.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "a.txt"
        ...     _ = atomic_write(path, lambda tmp: Path(tmp).write_text("hi"))
        ...     path.read_text()
        'hi'
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_torch_save(obj: Any, path: Path) -> Path:
    """``torch.save`` through :func:`atomic_write`."""
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


def write_json(path: Path, data: Mapping[str, Any]) -> Path:
    """Writes JSON atomically (:func:`atomic_write`)."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2, default=_json_default)
            f.write("\n")

    return atomic_write(path, write)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def save_episodes(episodes: Sequence[np.ndarray], path: str | os.PathLike) -> Path:
    """Saves episodes as ``states`` (all of them, concatenated, float32) and
    ``lengths`` (int64) in an ``.npz``; :func:`load_episodes` reads it back."""
    states = np.concatenate([np.asarray(e, dtype=np.float32) for e in episodes])
    lengths = np.array([len(e) for e in episodes], dtype=np.int64)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez adds no suffix
            np.savez_compressed(f, states=states, lengths=lengths)

    return atomic_write(path, write)


def load_episodes(path: str | os.PathLike) -> list[np.ndarray]:
    """The episodes written by :func:`save_episodes`."""
    with np.load(path) as data:
        states, lengths = data["states"], data["lengths"]
    return np.split(states, np.cumsum(lengths)[:-1])


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Reads a checkpoint written by this package (it holds pickled objects).

    Raises :class:`CheckpointVersionError` for another layout version, and
    whatever ``torch.load`` raises for a damaged file.
    """
    state = torch.load(path, weights_only=False)
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        version = state.get("version") if isinstance(state, dict) else None
        raise CheckpointVersionError(
            f"{path} is a version {version} checkpoint; this package "
            f"reads version {CHECKPOINT_VERSION}."
        )
    return state


# ---------------------------------------------------------------- the folder
class RunFolder:
    """A run's folder: ``config.json``, ``checkpoints/``, ``logs/``, ``figures/``.

    A run is *finished* when ``metrics.json`` exists; it is written last, in one
    rename, after everything else: a killed or failed run has no
    ``metrics.json`` and is never mistaken for a finished one.
    """

    CONFIG = "config.json"
    METRICS = "metrics.json"

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def logs(self) -> Path:
        return self.path / "logs"

    @property
    def figures(self) -> Path:
        return self.path / "figures"

    def is_finished(self) -> bool:
        return (self.path / self.METRICS).is_file()

    def checkpoint_paths(self) -> list[Path]:
        """The checkpoints, oldest first."""
        if not self.checkpoints.is_dir():
            return []
        return sorted(self.checkpoints.glob("frames_*.pt"))

    def latest_checkpoint(self) -> Path | None:
        paths = self.checkpoint_paths()
        return paths[-1] if paths else None

    def latest_policy(self) -> Path | None:
        """The latest full checkpoint, else the latest ``policy_frames_*.pt``
        (a results folder keeps only the final policy)."""
        latest = self.latest_checkpoint()
        if latest is not None or not self.checkpoints.is_dir():
            return latest
        policies = sorted(self.checkpoints.glob("policy_frames_*.pt"))
        return policies[-1] if policies else None

    def read_metrics(self) -> dict[str, Any]:
        """The finished run's ``metrics.json``."""
        return json.loads((self.path / self.METRICS).read_text())

    def read_config(self) -> dict[str, Any]:
        return json.loads((self.path / self.CONFIG).read_text())

    # ---------------------------------------------------------------- opening
    def check_new(self) -> None:
        """Raises unless a new run can start here (``FileExistsError``, ``OSError``)."""
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} exists and is not a folder.")
        if self.is_finished():
            raise FileExistsError(f"{self.path} already holds a finished run.")
        if (self.path / self.CONFIG).exists() or self.latest_checkpoint():
            raise FileExistsError(
                f"{self.path} holds an unfinished run: resume it, or choose "
                "another folder."
            )
        if self.path.is_dir() and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path} is not empty and holds no run.")
        self.check_writable()

    def create(self, config: Any) -> None:
        """Starts a new run here (:meth:`check_new`, then ``config.json``)."""
        self.check_new()
        for folder in (self.checkpoints, self.logs, self.figures):
            folder.mkdir(parents=True, exist_ok=True)
        write_json(self.path / self.CONFIG, config.to_dict())

    def open_for_resume(self) -> tuple[dict[str, Any], Path]:
        """The saved config and the latest checkpoint of an unfinished run."""
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path} does not exist: nothing to resume.")
        if self.is_finished():
            raise FileExistsError(f"{self.path} holds a finished run: nothing to do.")
        latest = self.latest_checkpoint()
        if latest is None or not (self.path / self.CONFIG).is_file():
            raise FileNotFoundError(f"{self.path} holds no checkpoint to resume.")
        self.check_writable()
        return self.read_config(), latest

    def load_latest_checkpoint(self) -> dict[str, Any]:
        """The newest checkpoint that loads; damaged newer ones are skipped.

        A truncated or corrupt file is skipped with a one-line
        ``RuntimeWarning`` naming it. Raises :class:`CheckpointError` when no
        checkpoint loads, and :class:`CheckpointVersionError` for one of
        another layout (a version is not damage: it is never skipped).
        """
        paths = self.checkpoint_paths()
        for path in reversed(paths):
            try:
                return load_checkpoint(path)
            except CheckpointVersionError:
                raise
            except Exception as exc:  # pickle, zip and EOF errors of torch.load
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                warnings.warn(
                    f"skipping unreadable checkpoint {path}: {reason}",
                    RuntimeWarning,
                    stacklevel=2,
                )
        raise CheckpointError(
            f"no checkpoint of {self.path} loads ({len(paths)} tried, each "
            "truncated or corrupt)."
        )

    def check_writable(self) -> None:
        """Creates the folder and writes a probe file; ``OSError`` if it cannot."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.path, prefix=".probe-"):
                pass
        except OSError as exc:
            raise OSError(f"{self.path} is not writable: {exc.strerror}.") from exc

    # -------------------------------------------------------------- writing
    def save_checkpoint(self, state: Mapping[str, Any], frames: int) -> Path:
        """Writes ``checkpoints/frames_<frames>.pt`` atomically; keeps the last two.

        Earlier checkpoints keep only their ``"policy"`` entry (for learning
        curves) in ``checkpoints/policy_frames_<frames>.pt``.
        """
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        path = self.checkpoints / f"frames_{frames:012d}.pt"
        atomic_torch_save(dict(state), path)
        if "policy" in state:
            atomic_torch_save(
                {"frames": frames, "policy": state["policy"]},
                self.checkpoints / f"policy_frames_{frames:012d}.pt",
            )
        for old in self.checkpoint_paths()[:-2]:
            old.unlink()
        return path

    def finish(self, metrics: Mapping[str, Any]) -> Path:
        """Writes ``metrics.json``, the mark of a finished run, in one rename."""
        path = self.path / self.METRICS
        write_json(path, dict(metrics))
        return path
