"""What a run logs: TorchRL's logger, the per-batch training metrics, progress.

``docs/training.md`` explains every logged metric.
"""

from __future__ import annotations

import csv
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.record.loggers.csv import CSVLogger

from torchrl_maxconddiv.envs import full_state
from torchrl_maxconddiv.evaluation import EVAL_GRIDS, cell_indices
from torchrl_maxconddiv.trainers.config import RunConfig
from torchrl_maxconddiv.trainers.run_folder import RunFolder

try:  # optional: only for its bar
    from tqdm import tqdm as _tqdm
except ImportError:  # pragma: no cover - tqdm is not a dependency
    _tqdm = None

__all__ = ["Progress", "TrainStats", "make_logger", "read_scalars", "restore_logger"]


def make_logger(config: RunConfig, run: RunFolder) -> Any:
    """TorchRL's ``CSVLogger`` in ``logs/`` (or TensorBoard / W&B when asked)."""
    if config.logger == "csv":
        return CSVLogger(exp_name="run", log_dir=str(run.logs))
    if config.logger == "tensorboard":  # optional dependencies: imported here
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="run", log_dir=str(run.logs))
    from torchrl.record.loggers.wandb import WandbLogger

    return WandbLogger(exp_name=run.path.name, save_dir=str(run.logs))


def restore_logger(logger: Any, state: Mapping[str, Any], run: RunFolder) -> None:
    """Loads the logger's counters and cuts the CSV files back to the checkpoint.

    A killed run may have logged rows after its last checkpoint; the resumed
    run logs them again, so they are removed first (CSV logger only: TensorBoard
    and W&B keep both copies of those steps).
    """
    logger.load_state_dict(state)
    scalars = state.get("local", {}).get("scalars")
    if scalars is None:
        return
    folder = Path(logger.experiment.log_dir) / "scalars"
    for path in folder.glob("**/*.csv"):
        name = path.relative_to(folder).with_suffix("").as_posix()
        keep = len(scalars.get(name, []))
        lines = path.read_text().splitlines(keepends=True)[:keep]
        path.write_text("".join(lines))


def read_scalars(run: RunFolder) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The CSV logger's scalars of a run: ``{name: (steps, values)}``."""
    folder = run.logs / "run" / "scalars"
    out = {}
    for path in sorted(folder.glob("**/*.csv")):
        name = path.relative_to(folder).with_suffix("").as_posix()
        with path.open() as f:
            rows = [(int(r[0]), float(r[1])) for r in csv.reader(f) if r]
        steps = np.array([r[0] for r in rows], dtype=np.int64)
        values = np.array([r[1] for r in rows], dtype=np.float64)
        out[name] = (steps, values)
    return out


class TrainStats:
    """Per-batch training metrics, and the cells the training data visited so far.

    :meth:`log_batch` logs (step = frames so far):

    - ``train/intrinsic_reward``: mean of ``("next", "intrinsic_reward")`` over
      the batch;
    - ``train/extrinsic_reward``: mean of the env's own reward;
    - ``train/visited_cells`` and ``train/visited_pct``: distinct cells of the
      env's evaluation grid among every state collected so far;
    - ``episode/intrinsic_return``, ``episode/extrinsic_return``,
      ``episode/length``: means over the episodes that ended in the batch
      (logged only when one did);
    - ``train/fps``: frames per second of the whole loop (collection and
      optimisation) since the start of this process.
    """

    def __init__(self, env_name: str) -> None:
        self.grid = EVAL_GRIDS[env_name]
        self.visited = np.zeros(self.grid.n_cells, dtype=bool)
        self.episodes = 0
        self._start = time.perf_counter()
        self._start_frames: int | None = None
        self.last: dict[str, float] = {}
        self.nonfinite = 0

    def state_dict(self) -> dict[str, Any]:
        return {
            "visited": self.visited.copy(),
            "episodes": self.episodes,
            "last": dict(self.last),
            "nonfinite": self.nonfinite,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.visited = np.array(state["visited"], dtype=bool)
        self.episodes = int(state["episodes"])
        self.last = dict(state["last"])
        self.nonfinite = int(state.get("nonfinite", 0))

    def zero_nonfinite(self, batch: TensorDictBase) -> int:
        """Writes 0 over the batch's non-finite rewards (the trained
        ``("next", "reward")`` and ``("next", "intrinsic_reward")``), counts
        them in :attr:`nonfinite` (``reward_nonfinite_count`` in
        ``metrics.json``) and warns at the first; returns the batch's count.
        A reward that writes 0 and counts by itself (``--method kl``) leaves
        none here."""
        nxt = batch["next"]
        found = 0
        for key in ("reward", "intrinsic_reward"):
            value = nxt.get(key)
            bad = ~torch.isfinite(value)
            if bad.any():
                count = int(bad.sum())
                if key == "reward":
                    found = count
                value.masked_fill_(bad, 0.0)
        if found and not self.nonfinite:
            warnings.warn(
                f"{found} non-finite intrinsic rewards in a batch: written as 0 "
                "and counted (reward_nonfinite_count in metrics.json); further "
                "ones are not warned about.",
                RuntimeWarning,
                stacklevel=2,
            )
        self.nonfinite += found
        return found

    def _cells(self, states: torch.Tensor) -> np.ndarray:
        states = states.reshape(-1, states.shape[-1]).double().numpy()
        return np.ravel_multi_index(
            tuple(cell_indices(states, self.grid).T), self.grid.bins
        )

    def log_batch(
        self,
        logger: Any,
        batch: TensorDictBase,
        frames: int,
        extra: Mapping[str, float] | None = None,
    ) -> dict[str, float]:
        """Logs the batch's metrics (and ``extra``, e.g. losses) at step ``frames``."""
        if self._start_frames is None:
            self._start_frames = frames - batch.numel()
        nxt = batch["next"]
        self.visited[self._cells(full_state(batch))] = True
        self.visited[self._cells(full_state(nxt))] = True
        metrics = {
            "train/intrinsic_reward": nxt["intrinsic_reward"].mean().item(),
            "train/extrinsic_reward": nxt["extrinsic_reward"].float().mean().item(),
            "train/visited_cells": float(self.visited.sum()),
            "train/visited_pct": 100.0 * self.visited.mean().item(),
        }
        done = nxt["done"].squeeze(-1)
        if done.any():
            self.episodes += int(done.sum())
            metrics["episode/intrinsic_return"] = (
                nxt["episode_intrinsic_reward"][done].mean().item()
            )
            metrics["episode/extrinsic_return"] = (
                nxt["episode_extrinsic_reward"][done].float().mean().item()
            )
            metrics["episode/length"] = nxt["step_count"][done].float().mean().item()
        elapsed = time.perf_counter() - self._start
        metrics["train/fps"] = (frames - self._start_frames) / max(elapsed, 1e-9)
        metrics.update(extra or {})
        for name, value in metrics.items():
            logger.log_scalar(name, value, step=frames)
        self.last = metrics
        return metrics


class Progress:
    """A progress bar (tqdm if installed) or a plain line every ``every`` batches.

    Shows frames, frames/s and the batch's mean intrinsic reward.
    """

    def __init__(self, total: int, initial: int, every: int, stream=None) -> None:
        self.total = total
        self.every = every
        self.stream = sys.stderr if stream is None else stream
        self.batches = 0
        self.bar = None
        if _tqdm is not None and every > 0:
            self.bar = _tqdm(
                total=total, initial=initial, unit="frames", file=self.stream
            )
        self.frames = initial

    def update(self, frames: int, metrics: Mapping[str, float]) -> None:
        self.batches += 1
        fps = metrics.get("train/fps", float("nan"))
        reward = metrics.get("train/intrinsic_reward", float("nan"))
        if self.bar is not None:
            self.bar.update(frames - self.frames)
            self.bar.set_postfix(fps=f"{fps:.0f}", r_int=f"{reward:.3g}")
        elif self.every and (self.batches % self.every == 0 or frames >= self.total):
            pct = 100.0 * frames / self.total
            print(
                f"frames {frames:>9d}/{self.total} ({pct:5.1f}%)  {fps:7.0f} frames/s"
                f"  intrinsic reward {reward:.4g}",
                file=self.stream,
                flush=True,
            )
        self.frames = frames

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
