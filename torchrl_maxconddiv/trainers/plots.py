"""Figures of a run folder (matplotlib, Agg backend: no display needed).

- :func:`plot_learning_curves`: visited cells over training (the training data's
  cumulative count, and the small evaluation of each checkpoint) and the
  cumulative intrinsic reward per episode, from the run's CSV logs;
- :func:`plot_states`: the evaluation's visited states on the env's grid.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchrl_maxconddiv.evaluation import EVAL_GRIDS

__all__ = ["plot_learning_curves", "plot_states"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(run, path: str | os.PathLike) -> Path:
    """Draws ``path`` (PNG) from ``run``'s CSV logs (a :class:`RunFolder`).

    Left: ``train/visited_cells`` and ``checkpoint/visited_cells`` against
    frames. Right: ``episode/intrinsic_return`` (the mean cumulative intrinsic
    reward of the episodes that ended in each batch) against frames.
    """
    from torchrl_maxconddiv.trainers.common import read_scalars

    scalars = read_scalars(run)
    if not scalars:
        raise FileNotFoundError(f"{run.path} has no CSV logs (logs/run/scalars).")
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, label, style in (
        ("train/visited_cells", "training data (cumulative)", "-"),
        ("checkpoint/visited_cells", "policy at checkpoint", "o-"),
    ):
        if name in scalars:
            steps, values = scalars[name]
            left.plot(steps, values, style, label=label)
    left.set_xlabel("frames")
    left.set_ylabel("visited cells")
    left.legend(loc="lower right")
    if "episode/intrinsic_return" in scalars:
        steps, values = scalars["episode/intrinsic_return"]
        right.plot(steps, values, ".-", markersize=3)
    right.set_xlabel("frames")
    right.set_ylabel("intrinsic return per episode")
    fig.suptitle(run.path.name)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_states(
    env_name: str, episodes: Sequence[np.ndarray], path: str | os.PathLike
) -> Path:
    """Draws the visit counts of the episodes' states on the env's grid (PNG)."""
    grid = EVAL_GRIDS[env_name]
    states = np.concatenate([np.asarray(e, dtype=np.float64) for e in episodes])
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 4))
    if len(grid.dims) == 2:
        i, j = grid.dims
        counts, xe, ye = np.histogram2d(
            states[:, i],
            states[:, j],
            bins=grid.bins,
            range=[(grid.lows[0], grid.highs[0]), (grid.lows[1], grid.highs[1])],
        )
        image = ax.pcolormesh(xe, ye, np.log1p(counts).T, cmap="viridis")
        fig.colorbar(image, ax=ax, label="log(1 + visits)")
        ax.set_xlabel(f"state[{i}]")
        ax.set_ylabel(f"state[{j}]")
    else:  # pragma: no cover - every default grid is 2-D
        ax.hist(states[:, grid.dims[0]], bins=grid.bins[0])
    ax.set_title(f"{env_name}: {len(states)} evaluation states")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
