"""Side-by-side figures of a results folder: one panel per group (method).

    python scripts/compare_figures.py RESULTS_DIR ENV [--seed 0]

For each ``RESULTS_DIR/<group>-seed<S>/`` with ``evaluation_states.npz``, draws
the kernel density of the final evaluation's states (the paper's Figs. 3-4,
:func:`torchrl_maxconddiv.trainers.plots.plot_kde`'s density and extent) of
seed ``S``, one panel per group, into ``RESULTS_DIR/kde_seed<S>.png``, and the
learning curves of those runs into ``RESULTS_DIR/learning_curves_seed<S>.png``
(``..._seed<S>_<ENV>.png`` where the run folders are named ``<ENV>-...``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from torchrl_maxconddiv.evaluation import EVAL_GRIDS, kde_grid
from torchrl_maxconddiv.trainers.common import RunFolder, load_episodes
from torchrl_maxconddiv.trainers.plots import (
    _AXES,
    _pyplot,
    kde_extent,
    plot_learning_curves,
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("env")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    prefix = f"{args.env}-" if any(args.out.glob(f"{args.env}-*")) else ""
    runs = sorted(
        p
        for p in args.out.glob(f"{prefix}*-seed{args.seed}")
        if (p / "evaluation_states.npz").is_file()
    )
    if not runs:
        raise SystemExit(f"no finished runs with evaluation states in {args.out}")
    grid = EVAL_GRIDS[args.env]
    points = {
        r: np.concatenate(load_episodes(r / "evaluation_states.npz"))[
            :, list(grid.dims[:2])
        ].astype(np.float64)
        for r in runs
    }
    # one extent for all panels: the union of each run's
    lows, highs = zip(*(kde_extent(args.env, p) for p in points.values()), strict=True)
    lows, highs = np.min(lows, axis=0), np.max(highs, axis=0)
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.8))
    axes = np.atleast_1d(axes)
    xlabel, ylabel = _AXES[args.env]
    for ax, run in zip(axes, runs, strict=True):
        xs, ys, density = kde_grid(points[run], lows, highs, (100, 100))
        if args.env in ("maze", "open_grid"):
            image = ax.pcolormesh(ys, xs, density, cmap="viridis", shading="auto")
            ax.invert_yaxis()
            ax.set_aspect("equal")
            ax.set_xlabel(ylabel)
            ax.set_ylabel(xlabel)
        else:
            image = ax.pcolormesh(xs, ys, density.T, cmap="viridis", shading="auto")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
        fig.colorbar(image, ax=ax, label="density")
        ax.set_title(f"{run.name}: {len(points[run])} states", fontsize=9)
    fig.tight_layout()
    tag = f"seed{args.seed}_{args.env}" if prefix else f"seed{args.seed}"
    path = args.out / f"kde_{tag}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    curves = args.out / f"learning_curves_{tag}.png"
    plot_learning_curves([RunFolder(r) for r in runs], curves)
    print(f"wrote {path} and {curves}")


if __name__ == "__main__":
    main()
