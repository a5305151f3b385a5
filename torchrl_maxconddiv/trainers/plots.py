"""Figures of a run folder (matplotlib, Agg backend: no display needed).

- :func:`plot_learning_curves`: visited cells over training (the training data's
  cumulative count, and the small evaluation of each checkpoint) and the
  cumulative intrinsic reward per episode, from the run's CSV logs;
- :func:`plot_states`: the evaluation's visited states on the env's grid;
- :func:`plot_kde`: their kernel density (the paper's Figs. 3-4 heatmaps);
- :func:`plot_method_curves`, :func:`plot_method_visits`: a comparison of
  methods (several seeds each): visited cells over training, and where each
  method's evaluation went;
- :func:`plot_side_by_side`: a few runs of one env in one picture (their
  evaluation heatmaps on the same axes, MountainCar's flag marked, and their
  learning curves): ``make demo``'s figure.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.evaluation import (
    EVAL_GRIDS,
    MOUNTAINCAR_FLAG,
    kde_grid,
    visit_counts,
)
from torchrl_maxconddiv.trainers.logs import read_scalars
from torchrl_maxconddiv.trainers.run_folder import RunFolder

__all__ = [
    "kde_extent",
    "plot_kde",
    "plot_learning_curves",
    "plot_method_curves",
    "plot_method_visits",
    "plot_side_by_side",
    "plot_states",
]

#: Axis labels of the evaluation grids' dimensions (``EVAL_GRIDS``).
_AXES = {
    "mountaincar": ("position x", "velocity"),
    "maze": ("row", "column"),
    "open_grid": ("row", "column"),
    "hopper": ("root x", "root x velocity"),
    "halfcheetah": ("root x", "root x velocity"),
    "ant": ("torso x", "torso y"),
}


class _Figures:
    """pyplot's ``subplots`` and ``close`` on plain ``Figure`` objects: no
    backend is chosen and no global figure is made, so the caller's
    matplotlib (a notebook's inline figures) is left as it was."""

    @staticmethod
    def subplots(*args, figsize=None, **kwargs):
        from matplotlib.figure import Figure

        fig = Figure(figsize=figsize)
        return fig, fig.subplots(*args, **kwargs)

    @staticmethod
    def close(fig) -> None:
        pass  # a plain Figure is freed with its last reference


def _pyplot() -> type[_Figures]:
    return _Figures


def _save(fig, plt, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _grid_image(ax, counts: np.ndarray, grid, top: float):
    """``counts`` (``grid.bins``, 2-D) as an image over the grid's box."""
    return ax.imshow(
        counts.T,
        origin="lower",
        extent=(grid.lows[0], grid.highs[0], grid.lows[1], grid.highs[1]),
        aspect="auto",
        vmin=0.0,
        vmax=top,
        cmap="viridis",
    )


def plot_learning_curves(runs, path: str | os.PathLike) -> Path:
    """Draws ``path`` (PNG) from the CSV logs of one run folder or several.

    ``runs``: a :class:`~torchrl_maxconddiv.trainers.run_folder.RunFolder` or a
    list of them (e.g. a MaxCondDiv run and its random baseline), one colour
    each. Left: ``train/visited_cells`` (line) and ``checkpoint/visited_cells``
    (dots) against frames. Right: ``episode/intrinsic_return``, the mean
    cumulative intrinsic reward of the episodes that ended in each batch.
    """
    runs = [runs] if isinstance(runs, RunFolder) else list(runs)
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, run in enumerate(runs):
        scalars = read_scalars(run)
        if not scalars:
            plt.close(fig)
            raise FileNotFoundError(f"{run.path} has no CSV logs (logs/run/scalars).")
        colour = f"C{k}"
        name = run.path.name
        if "train/visited_cells" in scalars:
            steps, values = scalars["train/visited_cells"]
            left.plot(steps, values, "-", color=colour, label=f"{name}: training data")
        if "checkpoint/visited_cells" in scalars:
            steps, values = scalars["checkpoint/visited_cells"]
            left.plot(
                steps,
                values,
                "o--",
                color=colour,
                label=f"{name}: policy at checkpoint",
            )
        if "episode/intrinsic_return" in scalars:
            steps, values = scalars["episode/intrinsic_return"]
            right.plot(steps, values, ".-", color=colour, markersize=3, label=name)
    left.set_xlabel("frames")
    left.set_ylabel("visited cells")
    if left.get_legend_handles_labels()[0]:
        left.legend(loc="best", fontsize="small", framealpha=0.6)
    right.set_xlabel("frames")
    right.set_ylabel("intrinsic return per episode")
    if len(runs) > 1 and right.get_legend_handles_labels()[0]:
        right.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return _save(fig, plt, path)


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
        xlabel, ylabel = _AXES.get(env_name, (f"state[{i}]", f"state[{j}]"))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    else:  # pragma: no cover - every default grid is 2-D
        ax.hist(states[:, grid.dims[0]], bins=grid.bins[0])
    ax.set_title(f"{env_name}: {len(states)} evaluation states")
    fig.tight_layout()
    return _save(fig, plt, path)


def kde_extent(env_name: str, points: np.ndarray) -> tuple[tuple, tuple]:
    """``(lows, highs)`` of an env's heatmap: the grid's range (maze, open grid,
    MountainCar) or the points' range padded by 10 % on each side (MuJoCo)."""
    grid = EVAL_GRIDS[env_name]
    # the MuJoCo grids are far wider than what short runs reach
    if env_facts(env_name).discrete:
        return tuple(grid.lows), tuple(grid.highs)
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = np.maximum(0.1 * (hi - lo), 1e-3)
    return tuple(lo - pad), tuple(hi + pad)


def plot_kde(
    env_name: str,
    episodes: Sequence[np.ndarray],
    path: str | os.PathLike,
    *,
    title: str | None = None,
    n: int = 100,
) -> Path:
    """Draws the Gaussian kernel density of the episodes' states (PNG).

    The two dimensions of the env's evaluation grid (``EVAL_GRIDS``), the
    density from :func:`~torchrl_maxconddiv.evaluation.kde_grid` (Scott's
    bandwidth) on ``n x n`` points over :func:`kde_extent`. The maze and open
    grid are drawn as the layout is printed: column to the right, row down.
    """
    grid = EVAL_GRIDS[env_name]
    states = np.concatenate([np.asarray(e, dtype=np.float64) for e in episodes])
    points = states[:, list(grid.dims[:2])]
    lows, highs = kde_extent(env_name, points)
    xs, ys, density = kde_grid(points, lows, highs, (n, n))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 4))
    xlabel, ylabel = _AXES.get(env_name, ("state[0]", "state[1]"))
    if env_facts(env_name).grid_cells:  # rows down, columns across
        image = ax.pcolormesh(ys, xs, density, cmap="viridis", shading="auto")
        ax.invert_yaxis()
        ax.set_aspect("equal")
        xlabel, ylabel = ylabel, xlabel
    else:
        image = ax.pcolormesh(xs, ys, density.T, cmap="viridis", shading="auto")
    fig.colorbar(image, ax=ax, label="density")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"{env_name}: KDE of {len(states)} states", fontsize=9)
    fig.tight_layout()
    return _save(fig, plt, path)


def plot_method_curves(
    runs: Mapping[str, Sequence[RunFolder]], path: str | os.PathLike
) -> Path:
    """Visited cells over training per method (PNG), from the runs' CSV logs.

    ``runs``: method -> its run folders (one per seed). Left: the training
    data's cumulative ``train/visited_cells``; right: the small evaluation of
    each checkpoint, ``checkpoint/visited_cells``. A line is the mean over
    seeds at the frames every seed logged, the band their minimum to maximum.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    keys = ("train/visited_cells", "checkpoint/visited_cells")
    for k, (method, folders) in enumerate(runs.items()):
        for ax, key in zip(axes, keys, strict=True):
            series = [read_scalars(folder).get(key) for folder in folders]
            series = [s for s in series if s is not None and len(s[0])]
            if not series:
                continue
            length = min(len(steps) for steps, _ in series)
            steps = series[0][0][:length]
            values = np.stack([v[:length] for _, v in series])
            ax.plot(steps, values.mean(0), color=f"C{k}", label=method)
            ax.fill_between(
                steps, values.min(0), values.max(0), color=f"C{k}", alpha=0.2
            )
    axes[0].set_title("training data: cells visited so far")
    axes[1].set_title("policy at each checkpoint: cells visited")
    for ax in axes:
        ax.set_xlabel("frames")
        ax.set_ylabel("visited cells")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, plt, path)


def plot_method_visits(
    env_name: str,
    states: Mapping[str, np.ndarray],
    path: str | os.PathLike,
) -> Path:
    """Where each method's evaluation went (PNG): one panel per method, the
    ``log(1 + visits)`` of its ``[T, D]`` states on the env's grid (the
    evaluation's cells, :func:`~torchrl_maxconddiv.evaluation.visit_counts`),
    on one colour scale."""
    grid = EVAL_GRIDS[env_name]
    if len(grid.dims) != 2:  # pragma: no cover - every default grid is 2-D
        raise ValueError(f"{env_name}'s grid is not 2-D.")
    counts = {m: np.log1p(visit_counts(s, grid)) for m, s in states.items()}
    top = max(float(c.max()) for c in counts.values()) or 1.0
    plt = _pyplot()
    n = len(counts)
    cols = min(n, 5)
    rows = -(-n // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.6 * cols + 1.0, 2.6 * rows), squeeze=False
    )
    xlabel, ylabel = _AXES.get(env_name, ("state[0]", "state[1]"))
    for k, (method, c) in enumerate(counts.items()):
        ax = axes[k // cols][k % cols]
        image = _grid_image(ax, c, grid, top)
        ax.set_title(f"{method}: {int((c > 0).sum())} cells", fontsize=8)
        ax.set_xlabel(xlabel, fontsize=7)
        if k % cols == 0:
            ax.set_ylabel(ylabel, fontsize=7)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.subplots_adjust(bottom=0.12, top=0.9, left=0.08, hspace=0.45)
    fig.colorbar(image, ax=axes.ravel().tolist(), label="log(1 + visits)")
    return _save(fig, plt, path)


def plot_side_by_side(runs: Sequence[RunFolder], path: str | os.PathLike) -> Path:
    """Runs of one env in one PNG: each run's evaluation states as
    ``log(1 + visits)`` on the env's grid (same axes and colour scale;
    MountainCar's flag as a dashed line), then every run's
    ``train/visited_cells`` against frames. Reads each run's
    ``config.json``, ``evaluation_states.npz`` and CSV logs."""
    from torchrl_maxconddiv.trainers.run_folder import EVAL_STATES, load_episodes

    envs = {run.read_config()["config"]["env"] for run in runs}
    if len(envs) != 1:
        raise ValueError(f"runs of one env only, got {sorted(envs)}.")
    (env_name,) = envs
    grid = EVAL_GRIDS[env_name]
    counts = [
        (
            run.path.name,
            np.log1p(
                visit_counts(
                    np.concatenate(load_episodes(run.path / EVAL_STATES)), grid
                )
            ),
        )
        for run in runs
    ]
    top = max(float(c.max()) for _, c in counts) or 1.0
    plt = _pyplot()
    n = len(runs)
    fig, axes = plt.subplots(1, n + 1, figsize=(3.2 * (n + 1), 3.2))
    xlabel, ylabel = _AXES.get(env_name, ("state[0]", "state[1]"))
    for ax, (name, c) in zip(axes[:n], counts, strict=True):
        image = _grid_image(ax, c, grid, top)
        if env_name == "mountaincar":
            ax.axvline(MOUNTAINCAR_FLAG, color="red", ls="--", lw=1, label="flag")
            ax.legend(fontsize=7, loc="upper left")
        ax.set_title(f"{name}: {int((c > 0).sum())} cells", fontsize=8)
        ax.set_xlabel(xlabel, fontsize=8)
    axes[0].set_ylabel(ylabel, fontsize=8)
    fig.colorbar(image, ax=axes[n - 1], label="log(1 + visits)")
    curves = axes[n]
    for k, run in enumerate(runs):
        scalars = read_scalars(run).get("train/visited_cells")
        if scalars is not None:
            curves.plot(*scalars, color=f"C{k}", label=run.path.name)
    curves.set_xlabel("frames", fontsize=8)
    curves.set_ylabel("cells visited in training", fontsize=8)
    curves.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, plt, path)
