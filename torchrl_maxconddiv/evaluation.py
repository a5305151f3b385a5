r"""Exploration metrics: visited cells, their entropy, and per-env task signals.

The metrics are plain NumPy functions of arrays of states. They follow the
discretisation of Hazan et al.'s MaxEnt code (the paper's MaxEnt baseline):
every chosen state dimension ``d`` is cut into ``bins[d]`` equal cells over
``[lows[d], highs[d]]`` with the inner edges
``np.linspace(lo, hi, n + 1)[1:-1]`` and :func:`numpy.digitize`, so a value
below ``lo`` falls in the first cell and one above ``hi`` in the last; a
*cell* is the tuple of per-dimension bin indices. :data:`EVAL_GRIDS` holds the
default grid of each env, ``docs/evaluation.md`` every default.

Two small functions connect the metrics to TorchRL, and are kept apart from
them: :func:`episodes_from_rollout` cuts a rollout (a TensorDict) into
episodes, and :func:`rollout_episodes` runs a policy (or random actions) for a
number of steps, ignoring ``done``, and returns those episodes.

Examples:
    >>> import numpy as np
    >>> grid = Grid(dims=(0,), lows=(0.0,), highs=(4.0,), bins=(4,))
    >>> states = np.array([[0.5], [0.7], [0.2], [3.5]])  # counts 3 and 1
    >>> metrics = exploration_metrics(states, grid)
    >>> metrics["visited_cells"], metrics["visited_pct"], metrics["n_cells"]
    (2, 50.0, 4)
    >>> round(metrics["entropy"], 4)  # -(0.75 ln 0.75 + 0.25 ln 0.25)
    0.5623
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import torch

from torchrl_maxconddiv.envs import ENV_FACTS, env_facts
from torchrl_maxconddiv.envs.maze import GOAL, LAYOUT_WALLS, MAZE_WALLS
from torchrl_maxconddiv.grid import Grid

__all__ = [
    "EVAL_GRIDS",
    "MOUNTAINCAR_FLAG",
    "TASK_METRICS",
    "Grid",
    "cell_entropy",
    "cell_indices",
    "cumulative_visited",
    "episodes_from_rollout",
    "evaluate_episodes",
    "exploration_metrics",
    "kde_grid",
    "maze_coverage",
    "mountaincar_flag_rate",
    "rollout_episodes",
    "visit_counts",
    "visited_cells",
    "visited_pct",
    "x_displacement",
    "xy_distance",
]


#: The evaluation grid of every env name (``EnvFacts.grid`` of the registry).
#: MuJoCo indices are those of observations *with* positions
#: (``exclude_current_positions_from_observation=False``), as ``make_env`` builds.
EVAL_GRIDS: dict[str, Grid] = {name: facts.grid for name, facts in ENV_FACTS.items()}


def _as_states(states: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2:
        raise ValueError(f"states must be [T, D], got shape {states.shape}.")
    return states


def cell_indices(states: np.ndarray, grid: Grid) -> np.ndarray:
    """The cell of each state: ``[T, len(grid.dims)]`` int64 bin indices.

    Args:
        states: ``[T, D]`` states (``D > max(grid.dims)``), finite.
        grid: the grid.
    """
    states = _as_states(states)
    if states.shape[1] <= max(grid.dims):
        raise ValueError(
            f"grid.dims {grid.dims} needs states with more than {max(grid.dims)} "
            f"dimensions, got {states.shape[1]}."
        )
    chosen = states[:, list(grid.dims)]
    if not np.isfinite(chosen).all():
        raise ValueError("states hold NaN or inf in the grid's dimensions.")
    return np.stack(
        [np.digitize(chosen[:, k], e) for k, e in enumerate(grid.edges())], axis=1
    ).astype(np.int64)


def _flat_cells(states: np.ndarray, grid: Grid) -> np.ndarray:
    cells = cell_indices(states, grid)
    return np.ravel_multi_index(tuple(cells.T), grid.bins)


def visit_counts(states: np.ndarray, grid: Grid) -> np.ndarray:
    """How many states fall in each cell: an int64 array of shape ``grid.bins``
    (its non-zero entries are :func:`visited_cells`)."""
    counts = np.zeros(grid.n_cells, dtype=np.int64)
    np.add.at(counts, _flat_cells(states, grid), 1)
    return counts.reshape(grid.bins)


def visited_cells(states: np.ndarray, grid: Grid) -> int:
    """The number of distinct cells the states fall in."""
    return int(np.unique(_flat_cells(states, grid)).size)


def visited_pct(states: np.ndarray, grid: Grid) -> float:
    """Visited cells as a percentage (0 to 100) of ``grid.n_cells``."""
    return 100.0 * visited_cells(states, grid) / grid.n_cells


def cumulative_visited(states: np.ndarray, grid: Grid) -> np.ndarray:
    """``[T]`` int64: the number of distinct cells among the first ``t + 1`` states.

    Non-decreasing; its last value is :func:`visited_cells`.
    """
    flat = _flat_cells(states, grid)
    new = np.zeros(flat.shape, dtype=np.int64)
    _, first = np.unique(flat, return_index=True)
    new[first] = 1
    return np.cumsum(new)


def cell_entropy(states: np.ndarray, grid: Grid) -> float:
    r"""Entropy (nats) of the empirical cell distribution, :math:`-\sum p \ln p`."""
    flat = _flat_cells(states, grid)
    if flat.size == 0:
        raise ValueError("the entropy of no states is undefined.")
    p = np.bincount(flat) / flat.size
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def exploration_metrics(states: np.ndarray, grid: Grid) -> dict[str, float | int]:
    """``visited_cells``, ``visited_pct`` (0-100), ``entropy`` (nats), ``n_cells``."""
    return {
        "visited_cells": visited_cells(states, grid),
        "visited_pct": visited_pct(states, grid),
        "entropy": cell_entropy(states, grid),
        "n_cells": grid.n_cells,
    }


# ---------------------------------------------------------------- task signals
def _episodes(episodes: Iterable[np.ndarray], ndim: int) -> list[np.ndarray]:
    out = [np.asarray(e, dtype=np.float64) for e in episodes]
    if not out:
        raise ValueError("no episodes given.")
    for e in out:
        if e.ndim != ndim or e.shape[0] == 0:
            raise ValueError(
                f"each episode must be a non-empty {ndim}-d array, got {e.shape}."
            )
    return out


#: The metrics each ``EnvFacts.task`` adds to :func:`evaluate_episodes`'s.
TASK_METRICS: dict[str, tuple[str, ...]] = {
    "flag_rate": ("flag_rate",),
    "maze": ("coverage", "reached_goal"),
    "open_grid": ("coverage",),
    "x_displacement": ("forward", "backward"),
    "xy_distance": ("xy_distance",),
}

#: MountainCar's flag position (gymnasium's ``goal_position``).
MOUNTAINCAR_FLAG = 0.5


def mountaincar_flag_rate(
    episodes_x: Iterable[np.ndarray],
    threshold: float = MOUNTAINCAR_FLAG,
    within: int = 400,
) -> float:
    """Fraction of episodes whose x reaches ``threshold`` within ``within`` steps.

    Args:
        episodes_x: one 1-d array of car positions per episode, ``x[0]`` the
            reset state, ``x[k]`` the position after ``k`` steps (so
            ``x[: within + 1]`` is searched).
        threshold: the flag's position (gymnasium's ``goal_position``). Default 0.5.
        within: step budget. Default 400 (the paper's Table 4 task).
    """
    eps = _episodes(episodes_x, 1)
    return float(np.mean([bool((e[: within + 1] >= threshold).any()) for e in eps]))


def maze_coverage(
    positions: np.ndarray,
    walls: np.ndarray = MAZE_WALLS,
    goal: tuple[int, int] = GOAL,
) -> dict[str, float | int | bool]:
    """How much of a maze's free space the positions cover, and whether the goal.

    Args:
        positions: ``[T, 2]`` ``(row, col)`` positions (rounded to integers).
        walls: ``[H, W]`` bool wall mask. Default :data:`MAZE_WALLS`.
        goal: the goal cell. Default ``(19, 19)``.

    Returns:
        ``free_cells`` (free cells of the layout), ``visited_free_cells``,
        ``coverage`` (their ratio, 0 to 1), ``reached_goal``.
    """
    positions = np.rint(_as_states(positions)).astype(np.int64)
    walls = np.asarray(walls, dtype=bool)
    inside = (positions >= 0).all(1) & (positions < walls.shape).all(1)
    if not inside.all():
        raise ValueError("positions outside the maze.")
    if walls[positions[:, 0], positions[:, 1]].any():
        raise ValueError("positions inside a wall.")
    visited = {tuple(p) for p in positions.tolist()}
    free = int((~walls).sum())
    return {
        "free_cells": free,
        "visited_free_cells": len(visited),
        "coverage": len(visited) / free,
        "reached_goal": tuple(goal) in visited,
    }


def x_displacement(episodes: Iterable[np.ndarray], dim: int = 0) -> dict[str, float]:
    """Farthest forward and backward move along one state dimension.

    Args:
        episodes: one ``[T_k, D]`` array of states per episode.
        dim: the position dimension (0: root x for Hopper and HalfCheetah).

    Returns:
        ``forward``: the max over episodes of ``max(x - x[0])`` (``>= 0``);
        ``backward``: the min over episodes of ``min(x - x[0])`` (``<= 0``).
    """
    eps = _episodes(episodes, 2)
    moves = [e[:, dim] - e[0, dim] for e in eps]
    return {
        "forward": float(max(m.max() for m in moves)),
        "backward": float(min(m.min() for m in moves)),
    }


def xy_distance(
    episodes: Iterable[np.ndarray], dims: tuple[int, int] = (0, 1)
) -> float:
    """The max over episodes of the largest distance from the start in the plane.

    Args:
        episodes: one ``[T_k, D]`` array of states per episode.
        dims: the x and y dimensions (Ant's torso: 0 and 1).
    """
    eps = _episodes(episodes, 2)
    return float(
        max(np.linalg.norm(e[:, dims] - e[0, dims], axis=1).max() for e in eps)
    )


def evaluate_episodes(name: str, episodes: Sequence[np.ndarray]) -> dict[str, Any]:
    """Every metric of an env: the grid metrics plus that env's task signals.

    Args:
        name: an env name of ``make_env`` (a key of :data:`EVAL_GRIDS`).
        episodes: one ``[T_k, D]`` array of states per episode, as returned by
            :func:`rollout_episodes`. The grid metrics use all of their states,
            concatenated in order.

    Returns:
        :func:`exploration_metrics`, plus ``flag_rate`` (MountainCar),
        :func:`maze_coverage`'s keys (maze, open grid), ``forward`` and
        ``backward`` (Hopper, HalfCheetah), ``xy_distance`` (Ant).
    """
    if name not in ENV_FACTS:
        raise ValueError(f"Unknown env name {name!r}; valid names: {list(ENV_FACTS)}.")
    facts = env_facts(name)
    eps = _episodes(episodes, 2)
    states = np.concatenate(eps)
    metrics: dict[str, Any] = exploration_metrics(states, facts.grid)
    if facts.task == "flag_rate":
        metrics["flag_rate"] = mountaincar_flag_rate([e[:, 0] for e in eps])
    elif facts.task in ("maze", "open_grid"):  # the env's own layout
        metrics.update(maze_coverage(states[:, :2], LAYOUT_WALLS[facts.layout]))
    elif facts.task == "x_displacement":
        metrics.update(x_displacement(eps, 0))
    else:  # "xy_distance"
        metrics["xy_distance"] = xy_distance(eps, (0, 1))
    return metrics


# ------------------------------------------------------- kernel density
def kde_grid(
    points: np.ndarray,
    lows: Sequence[float],
    highs: Sequence[float],
    n: Sequence[int] = (100, 100),
    bandwidth: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""A 2-D Gaussian kernel density estimate of ``points`` on a regular grid.

    The density at ``(x, y)`` is
    :math:`\frac{1}{N} \sum_k \mathcal{N}(x; p_{k,0}, h_0^2)\,
    \mathcal{N}(y; p_{k,1}, h_1^2)`: one axis-aligned Gaussian per point (a
    diagonal bandwidth; ``scipy.stats.gaussian_kde`` uses the points' full
    covariance instead). The default bandwidth is Scott's rule per dimension,
    :math:`h_d = \mathrm{std}_d \, N^{-1/6}`, with a floor of 1 % of the
    range (so a constant coordinate still gives a finite bump). The sum is
    separable, so it costs ``O(N (n_0 + n_1) + N n_0 n_1)`` as two small
    matrix products, with no ``N x n_0 n_1`` array.

    Args:
        points: ``[N, 2]`` (N >= 1), finite.
        lows, highs: the grid's range per dimension.
        n: grid points per dimension (the grid includes both ends).
        bandwidth: ``(h_0, h_1)``, positive; ``None``: Scott's rule.

    Returns:
        ``(xs, ys, density)``: the grid's coordinates ``[n_0]``, ``[n_1]`` and the
        density ``[n_0, n_1]`` (``density[i, j]`` at ``(xs[i], ys[j])``),
        normalised over the whole plane (mass outside the range is not
        renormalised in).

    Examples:
        >>> xs, ys, d = kde_grid(np.zeros((1, 2)), (-1, -1), (1, 1), (3, 3), (1, 1))
        >>> round(float(d[1, 1]), 6)  # 1 / (2 pi)
        0.159155
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"points must be [N >= 1, 2], got {points.shape}.")
    if not np.isfinite(points).all():
        raise ValueError("points must be finite.")
    lows = np.asarray(lows, dtype=np.float64)
    highs = np.asarray(highs, dtype=np.float64)
    if bandwidth is None:
        floor = 0.01 * (highs - lows)
        h = np.maximum(points.std(axis=0) * len(points) ** (-1 / 6), floor)
    else:
        h = np.asarray(bandwidth, dtype=np.float64)
        if h.shape != (2,) or not (h > 0).all():
            raise ValueError(f"bandwidth must be two positive numbers, got {h}.")
    xs = np.linspace(lows[0], highs[0], int(n[0]))
    ys = np.linspace(lows[1], highs[1], int(n[1]))

    def kernel(axis: np.ndarray, coords: np.ndarray, width: float) -> np.ndarray:
        z = (axis[None, :] - coords[:, None]) / width
        return np.exp(-0.5 * z * z) / (math.sqrt(2 * math.pi) * width)

    kx = kernel(xs, points[:, 0], h[0])  # [N, n_0]
    ky = kernel(ys, points[:, 1], h[1])  # [N, n_1]
    return xs, ys, kx.T @ ky / len(points)


# ------------------------------------------------------------ TorchRL glue
def episodes_from_rollout(rollout: Any, key: str = "observation") -> list[np.ndarray]:
    """Cuts a rollout (a TensorDict ``[*B, T]``) into its episodes' states.

    An episode is ``[s_0, s_1, ..., s_end]``: its reset state (``rollout[key]``
    at its first step) and every state reached (``rollout["next", key]``),
    the final one included: a state where the episode terminated (MountainCar's
    flag) is counted. Episodes end where ``("next", "done")`` is true; the last
    one may be unfinished. Batched rollouts are cut env by env (env 0 first).

    Returns:
        a list of ``[T_k + 1, D]`` float64 arrays.
    """
    batch = tuple(rollout.batch_size)
    if not batch:
        raise ValueError("the rollout has no time dimension.")
    steps = batch[-1]

    def _array(k: Any) -> np.ndarray:
        return rollout[k].detach().cpu().numpy().astype(np.float64)

    obs = _array(key)
    width = math.prod(obs.shape[len(batch) :])
    obs = obs.reshape(-1, steps, width)
    nxt = _array(("next", key)).reshape(obs.shape)
    done = _array(("next", "done")).reshape(obs.shape[0], steps).astype(bool)
    episodes = []
    for o, n, d in zip(obs, nxt, done, strict=True):
        start = 0
        for t in range(steps):
            if d[t] or t == steps - 1:
                episodes.append(
                    np.concatenate([o[start : start + 1], n[start : t + 1]])
                )
                start = t + 1
    return episodes


def rollout_episodes(
    env: Any,
    n_steps: int,
    policy: Callable | None = None,
    *,
    seed: int | None = None,
    key: str = "observation",
) -> list[np.ndarray]:
    """Runs ``policy`` (random actions if ``None``) for ``n_steps``, ignoring ``done``.

    Calls ``env.rollout(n_steps, policy, break_when_any_done=False)`` (the env
    resets itself after every episode end) and returns
    :func:`episodes_from_rollout` of it. With ``seed``, the env is seeded and
    the rollout runs under a forked torch RNG seeded with ``seed`` (random
    actions come from torch's global generator), so the call is reproducible and
    leaves the caller's RNG untouched. Choose the policy's exploration mode
    yourself (e.g. under ``torchrl.envs.utils.set_exploration_type``).

    Args:
        env: a TorchRL env, e.g. from :func:`~torchrl_maxconddiv.envs.make_env`.
        n_steps: the number of steps (per env of a batched env).
        policy: a TorchRL policy, or ``None`` for ``env.rand_action``.
        seed: optional seed, see above.
        key: the observation key.
    """
    fork = torch.random.fork_rng(devices=[]) if seed is not None else None
    with fork or contextlib.nullcontext():
        if seed is not None:
            env.set_seed(seed)
            torch.manual_seed(seed)
        rollout = env.rollout(n_steps, policy, break_when_any_done=False)
    return episodes_from_rollout(rollout, key)
