r"""The thought experiment of the MaxCondDiv paper (Section 4.1, Fig. 2).

A 2-D open world without walls. Every trial starts at ``(100, 100)``; at each of
``steps`` steps the agent picks a direction and moves one unit. Four exploration
policies are compared over ``trials`` trials each:

``random``
    a direction drawn uniformly from :math:`[0, 2\pi)`.
``maxent``, ``maxjdiv``, ``maxconddiv``
    the paper's "retrospective step": a greedy one-step choice. At every step the
    agent draws ``n_directions`` candidate directions, evenly spaced and rotated
    together by one random offset in :math:`[0, 2\pi / K)` (fresh for every trial
    and step, so headings are not confined to a lattice), scores each candidate
    by its objective *after* the move, and takes the best one (ties, within a
    relative ``1e-9``, broken uniformly at random).

Objectives:

``maxent``
    Shannon entropy (natural log) of the histogram of visited states
    :math:`s_0, \dots, s_{t+1}` (the whole trajectory so far, candidate move
    included) over unit cells centred on the integer points (so the start lies at
    a cell centre and every move leaves the current cell or enters a neighbour).
``maxjdiv``
    :func:`torchrl_maxconddiv.joint_csd` of the FIFO window.
``maxconddiv``
    :func:`torchrl_maxconddiv.ccsd` of the FIFO window.
``maxent_kde`` (an ablation, not in the default run)
    the Rényi-2 entropy of a Gaussian KDE (width ``sigma``) of all visited
    states, instead of the histogram's Shannon entropy.

The window holds the last ``n = min(t + 1, window)`` transitions, the candidate
one included, and is cut into former and current as
:class:`torchrl_maxconddiv.MaxCondDivTransform` cuts its windows
(:func:`torchrl_maxconddiv.window.split_bounds`): with ``split="halves"`` (the
default) former = the oldest ``n // 2`` and current = the rest; with
``split="overlap"`` former = the ``n - 1`` earlier transitions and current = all
``n``; with ``split="newest"`` (or ``"last"``, its earlier name here) former =
the ``n - 1`` earlier transitions and current = the candidate one alone (the
paper's narrative of Section 4.1 compares the new move with the buffer). In all,
``x = (s_t, a_t)``,
``a_t`` the 2-D unit displacement vector (not the angle, which wraps around at
:math:`2\pi`), ``y = s_{t+1}`` and kernel width ``sigma`` on both. The paper's
Table 2 gives ``(sigma, 2 tau) = (1, 50)``. While ``n < 2`` (the first step)
every candidate scores 0, so the first direction is random.

All candidates of all trials of one policy are scored in one batched estimator
call per step, in float64.

Run ``python -m torchrl_maxconddiv.experiments.thought_experiment --out DIR``:
it writes ``DIR/metrics.json``, ``DIR/config.json``, ``DIR/timing.json`` and
``DIR/fireworks.png``. See ``docs/thought_experiment.md``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from torchrl_maxconddiv.functional import ccsd, joint_csd, log_gaussian_kernel
from torchrl_maxconddiv.window import SPLITS as _WINDOW_SPLITS
from torchrl_maxconddiv.window import split_bounds

__all__ = [
    "ALL_POLICIES",
    "POLICIES",
    "SPLITS",
    "START",
    "candidate_directions",
    "entropy_scores",
    "greedy_choice",
    "kde_entropy_scores",
    "main",
    "plot_fireworks",
    "run_thought_experiment",
    "simulate",
    "trajectory_metrics",
    "window_scores",
]

#: The paper's policies, in the order of its Fig. 2 (the default run).
POLICIES: tuple[str, ...] = ("random", "maxent", "maxjdiv", "maxconddiv")
#: Every policy: the paper's, then ablations (``maxent_kde``: see
#: :func:`kde_entropy_scores`).
ALL_POLICIES: tuple[str, ...] = (*POLICIES, "maxent_kde")
#: Where every trial starts.
START: tuple[float, float] = (100.0, 100.0)

_LABELS = {
    "random": "Random",
    "maxent": "MaxEnt",
    "maxjdiv": "MaxJDiv",
    "maxconddiv": "MaxCondDiv",
    "maxent_kde": "MaxEnt (KDE Rényi-2)",
}
_DIVERGENCES: dict[str, Callable[..., Tensor]] = {
    "maxjdiv": joint_csd,
    "maxconddiv": ccsd,
}
Split = Literal["halves", "overlap", "newest", "last"]
#: The former/current splits of the divergence window (see :func:`window_scores`):
#: the transform's (:data:`torchrl_maxconddiv.window.SPLITS`), and ``"last"``, the
#: name this experiment gave ``"newest"`` first (its committed runs use it).
SPLITS: tuple[str, ...] = (*_WINDOW_SPLITS, "last")
_ALIASES = {"last": "newest"}
_DTYPE = torch.float64
_TIE_RTOL = 1e-9
_FILES = ("config.json", "timing.json", "fireworks.png", "metrics.json")


def candidate_directions(
    trials: int, n_directions: int, generator: torch.Generator
) -> Tensor:
    r"""``n_directions`` evenly spaced unit vectors per trial, randomly rotated.

    Angles are :math:`\varphi + 2\pi k / K`, ``k = 0 .. K-1``, with one offset
    :math:`\varphi \sim U[0, 2\pi / K)` per trial.

    Returns:
        ``[trials, n_directions, 2]``, float64.

    Examples:
        >>> d = candidate_directions(3, 8, torch.Generator().manual_seed(0))
        >>> d.shape
        torch.Size([3, 8, 2])
        >>> bool(torch.allclose(d.norm(dim=-1), torch.ones(3, 8, dtype=d.dtype)))
        True
    """
    step = 2 * math.pi / n_directions
    offset = torch.rand(trials, 1, generator=generator, dtype=_DTYPE) * step
    angles = offset + step * torch.arange(n_directions, dtype=_DTYPE)
    return torch.stack([angles.cos(), angles.sin()], dim=-1)


def window_scores(
    states: Tensor,
    actions: Tensor,
    candidates: Tensor,
    divergence: Callable[..., Tensor],
    *,
    sigma: float = 1.0,
    window: int = 50,
    split: Split = "halves",
) -> Tensor:
    """The divergence of the FIFO window after each candidate move, batched.

    Args:
        states: the states so far, ``s_0 .. s_t``, ``[trials, t + 1, 2]``.
        actions: the moves so far, ``a_0 .. a_{t-1}``, ``[trials, t, 2]``.
        candidates: candidate moves ``a_t``, ``[trials, K, 2]``.
        divergence: :func:`~torchrl_maxconddiv.ccsd` or
            :func:`~torchrl_maxconddiv.joint_csd`.
        sigma: kernel width on ``x = (s_t, a_t)`` and ``y = s_{t+1}``.
        window: the window size ``2 tau``.
        split: how the last ``n = min(t + 1, window)`` transitions (the
            candidate one last) are cut into former and current, as
            :class:`~torchrl_maxconddiv.MaxCondDivTransform` cuts its windows
            (:func:`~torchrl_maxconddiv.window.split_bounds`). ``"halves"``:
            former = the oldest ``n // 2``, current = the rest.
            ``"overlap"``: former = the ``n - 1`` earlier ones, current = all
            ``n``. ``"newest"`` (or ``"last"``, the same): former = the
            ``n - 1`` earlier ones, current = the candidate transition alone
            (the reading of the paper's narrative of Section 4.1, in which the
            new move is compared with the buffer).

    Returns:
        ``[trials, K]``: the divergence between former and current; 0 while
        ``n < 2``. One call of ``divergence`` for all trials and candidates.

    Examples:
        >>> states = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
        >>> actions = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
        >>> ahead_back = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]], dtype=torch.float64)
        >>> window_scores(states, actions, ahead_back, ccsd)  # |y_c - y_f| = 1 for both
        tensor([[1., 1.]], dtype=torch.float64)
    """
    trials, k = candidates.shape[:2]
    t = actions.shape[-2]
    past = min(t, window - 1)
    n = past + 1
    if n < 2:
        return candidates.new_zeros(trials, k)
    s_t = states[:, -1]
    x_past = torch.cat([states[:, t - past : t], actions[:, t - past :]], dim=-1)
    y_past = states[:, t - past + 1 : t + 1]
    x_cand = torch.cat([s_t[:, None].expand(trials, k, 2), candidates], dim=-1)
    y_cand = s_t[:, None] + candidates
    n_former, first = split_bounds(n, _ALIASES.get(split, split))
    # The former part never holds the candidate: broadcast it to every one.
    x_f, y_f = x_past[:, None, :n_former], y_past[:, None, :n_former]
    x_rest = x_past[:, None, first:].expand(trials, k, -1, -1)
    y_rest = y_past[:, None, first:].expand(trials, k, -1, -1)
    x_c = torch.cat([x_rest, x_cand[:, :, None]], dim=-2)
    y_c = torch.cat([y_rest, y_cand[:, :, None]], dim=-2)
    return divergence(x_f, y_f, x_c, y_c, sigma=sigma)


def _cells(positions: Tensor) -> Tensor:
    """One int64 id per unit cell centred on the integer points.

    The start lies at a cell centre. Ids are ``ix * 2**32 + iy``, distinct for
    ``|ix|, |iy| < 2**31``.
    """
    ij = torch.round(positions).to(torch.int64)
    return ij[..., 0] * 2**32 + ij[..., 1]


def entropy_scores(states: Tensor, candidates: Tensor) -> Tensor:
    """Shannon entropy of the visited-cell histogram after each candidate move.

    The histogram counts the unit cells (centred on the integer points) of
    ``s_0 .. s_t`` and of ``s_t + a`` for candidate ``a``; the entropy is
    ``log N - (1/N) sum_c n_c log n_c`` over its ``N = t + 2`` states.

    Args:
        states: ``s_0 .. s_t``, ``[trials, t + 1, 2]``.
        candidates: ``[trials, K, 2]``.

    Returns:
        ``[trials, K]``.

    Examples:
        >>> states = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
        >>> back_ahead = torch.tensor([[[-1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
        >>> entropy_scores(states, back_ahead)  # log 3 - 2 log 2 / 3, then log 3
        tensor([[0.6365, 1.0986]], dtype=torch.float64)
    """
    visited = _cells(states)
    n = visited.shape[-1] + 1
    # sum_c n_c log n_c = sum over visited states of log(count of its cell).
    same = visited[:, :, None] == visited[:, None, :]
    sum_nlogn = same.sum(-1).to(states.dtype).log().sum(-1, keepdim=True)
    landing = _cells(states[:, -1:] + candidates)
    m = (landing[:, :, None] == visited[:, None, :]).sum(-1).to(states.dtype)
    sum_nlogn = sum_nlogn - torch.xlogy(m, m) + torch.xlogy(m + 1, m + 1)
    return math.log(n) - sum_nlogn / n


def kde_entropy_scores(
    states: Tensor, candidates: Tensor, sigma: float = 1.0
) -> Tensor:
    r"""Rényi-2 entropy of a Gaussian KDE of the visited states, per candidate.

    An ablation of ``maxent`` (policy ``maxent_kde``): with the ``N = t + 2``
    states :math:`s_0, \dots, s_t, s_t + a`,

    .. math::

        H_2 = -\log \frac{1}{N^2} \sum_{i, j} \exp\left(
            -\frac{\lVert s_i - s_j \rVert^2}{2 \sigma^2}\right),

    the kernel's normalising constant left out (it shifts every candidate alike).
    Unlike the histogram, it tells apart new states by how far they lie from the
    visited ones.

    Args:
        states: ``s_0 .. s_t``, ``[trials, t + 1, 2]``.
        candidates: ``[trials, K, 2]``.
        sigma: kernel width.

    Returns:
        ``[trials, K]``.

    Examples:
        >>> states = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
        >>> back_ahead = torch.tensor([[[-1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
        >>> s = kde_entropy_scores(states, back_ahead)
        >>> bool(s[0, 1] > s[0, 0])  # ahead is farther from the visited states
        True
    """
    n = states.shape[-2] + 1
    log_old = log_gaussian_kernel(states, states, sigma).flatten(-2).logsumexp(-1)
    new = states[:, -1:] + candidates
    log_new = log_gaussian_kernel(new, states, sigma).logsumexp(-1)
    log_total = torch.stack(
        torch.broadcast_tensors(
            log_old[:, None], log_new + math.log(2), torch.zeros_like(log_new)
        )
    ).logsumexp(0)
    return 2 * math.log(n) - log_total


def greedy_choice(scores: Tensor, generator: torch.Generator) -> Tensor:
    """Index of the best candidate per row; ties broken uniformly at random.

    Scores within ``1e-9 * (1 + |max|)`` of the row's maximum count as tied.

    Args:
        scores: ``[trials, K]``.
        generator: draws the tie-breaking keys.

    Returns:
        ``[trials]``, int64.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> greedy_choice(torch.tensor([[0.0, 2.0, 1.0], [5.0, 4.0, 3.0]]), g)
        tensor([1, 0])
    """
    best = scores.max(dim=-1, keepdim=True).values
    tied = scores >= best - _TIE_RTOL * (1 + best.abs())
    keys = torch.rand(scores.shape, generator=generator, dtype=torch.float64)
    return torch.where(tied, keys, -1.0).argmax(dim=-1)


def simulate(
    policy: str,
    trials: int,
    steps: int,
    generator: torch.Generator,
    *,
    n_directions: int = 16,
    sigma: float = 1.0,
    window: int = 50,
    split: Split = "halves",
) -> np.ndarray:
    """Roll out one policy in all trials at once.

    Args:
        policy: one of :data:`ALL_POLICIES`.
        trials: number of independent trials.
        steps: moves per trial.
        generator: the only source of randomness.
        n_directions: candidates per step of the greedy policies.
        sigma: kernel width of ``maxjdiv``, ``maxconddiv`` and ``maxent_kde``.
        window: their window size ``2 tau``.
        split: their former/current split (see :func:`window_scores`).

    Returns:
        positions ``[trials, steps + 1, 2]`` (float64), ``[:, 0]`` the start.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> simulate("maxconddiv", trials=2, steps=5, generator=g).shape
        (2, 6, 2)
    """
    _check_policies([policy])
    _check_split(split)
    states = torch.empty(trials, steps + 1, 2, dtype=_DTYPE)
    states[:, 0] = torch.tensor(START, dtype=_DTYPE)
    actions = torch.empty(trials, steps, 2, dtype=_DTYPE)
    rows = torch.arange(trials)
    for t in range(steps):
        if policy == "random":
            theta = torch.rand(trials, generator=generator, dtype=_DTYPE) * 2 * math.pi
            move = torch.stack([theta.cos(), theta.sin()], dim=-1)
        else:
            cand = candidate_directions(trials, n_directions, generator)
            if policy == "maxent":
                scores = entropy_scores(states[:, : t + 1], cand)
            elif policy == "maxent_kde":
                scores = kde_entropy_scores(states[:, : t + 1], cand, sigma=sigma)
            else:
                scores = window_scores(
                    states[:, : t + 1],
                    actions[:, :t],
                    cand,
                    _DIVERGENCES[policy],
                    sigma=sigma,
                    window=window,
                    split=split,
                )
            move = cand[rows, greedy_choice(scores, generator)]
        actions[:, t] = move
        states[:, t + 1] = states[:, t] + move
    return states.numpy()


def trajectory_metrics(trajectories: np.ndarray) -> dict[str, float]:
    """Summary statistics of ``[trials, steps + 1, 2]`` unit-step trajectories.

    - ``final_distance_mean`` / ``_std``: distance from the start after the last
      step (std with ``ddof=0``);
    - ``max_distance_mean``: the farthest distance from the start reached;
    - ``radialness_mean``: final distance / path length (``steps``; every step
      has unit length): 1 for a straight line, about ``sqrt(pi / (4 steps))``
      for a random walk;
    - ``cells_visited_mean``: distinct unit cells (centred on the integer points)
      among the ``steps + 1`` positions: how much ground one trial covers;
    - ``final_direction_resultant``: length of the mean unit vector of the
      trials' final displacements: 0 if trials head off in all directions
      evenly, 1 if all head the same way (about ``1 / sqrt(trials)`` for
      isotropic random headings);
    - ``turn_median_deg``: median absolute change of heading between consecutive
      steps, in degrees, over all steps of all trials: 0 for a straight line,
      90 for a random walk, 180 for going back and forth.

    Examples:
        >>> line = np.stack([np.arange(4.0), np.zeros(4)], axis=-1)[None]
        >>> m = trajectory_metrics(line)
        >>> m["final_distance_mean"], m["radialness_mean"], m["cells_visited_mean"]
        (3.0, 1.0, 4.0)
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    steps = traj.shape[1] - 1
    disp = traj - traj[:, :1]
    dist = np.linalg.norm(disp, axis=-1)
    final = dist[:, -1]
    cells = np.round(traj).astype(np.int64)
    visited = [len(np.unique(c, axis=0)) for c in cells]
    heading = disp[:, -1] / np.maximum(final, 1e-12)[:, None]
    moves = np.diff(traj, axis=1)
    angle = np.degrees(np.arctan2(moves[..., 1], moves[..., 0]))
    turn = np.abs((np.diff(angle, axis=1) + 180.0) % 360.0 - 180.0)
    return {
        "final_distance_mean": float(final.mean()),
        "final_distance_std": float(final.std()),
        "max_distance_mean": float(dist.max(axis=1).mean()),
        "radialness_mean": float((final / max(steps, 1)).mean()),
        "cells_visited_mean": float(np.mean(visited)),
        "final_direction_resultant": float(np.linalg.norm(heading.mean(axis=0))),
        "turn_median_deg": float(np.median(turn)) if turn.size else 0.0,
    }


def _policy_seed(seed: int, policy: str) -> int:
    """A per-policy seed: a subset of policies reproduces the full run's trials."""
    index = ALL_POLICIES.index(policy)
    state = np.random.SeedSequence([seed, index]).generate_state(1)
    return int(state[0])


def _check_policies(policies: Sequence[str]) -> list[str]:
    if isinstance(policies, str):
        policies = [policies]
    policies = list(policies)
    if not policies:
        raise ValueError(
            f"policies must name at least one of {', '.join(ALL_POLICIES)}."
        )
    unknown = [p for p in policies if p not in ALL_POLICIES]
    if unknown:
        raise ValueError(
            f"unknown policy {', '.join(map(repr, unknown))}; "
            f"choose from {', '.join(ALL_POLICIES)}."
        )
    if len(set(policies)) != len(policies):
        raise ValueError(f"policies must not repeat, got {policies}.")
    return policies


def _check_split(split: object) -> str:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}.")
    return str(split)


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return int(value)


def _resolve_config(
    policies: Sequence[str],
    trials: int,
    steps: int,
    seed: int,
    n_directions: int,
    sigma: float,
    window: int,
    split: str,
) -> dict:
    if isinstance(sigma, bool) or not isinstance(sigma, Real):
        raise TypeError(f"sigma must be a real number, got {sigma!r}.")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma!r}.")
    return {
        "policies": _check_policies(policies),
        "trials": _check_int("trials", trials, 1),
        "steps": _check_int("steps", steps, 1),
        "seed": _check_int("seed", seed, 0),
        "n_directions": _check_int("n_directions", n_directions, 2),
        "sigma": float(sigma),
        "window": _check_int("window", window, 2),
        "split": _check_split(split),
        "start": list(START),
        "step_length": 1.0,
        "candidates": "n_directions evenly spaced, one random rotation per trial "
        "and step; greedy argmax, ties within 1e-9 relative broken at random",
        "maxent_objective": "Shannon entropy (nats) of the histogram of all "
        "visited states over unit cells centred on integer points",
        "divergence_window": "last n = min(t + 1, window) transitions incl. the "
        "candidate; split 'halves': former = oldest n // 2, current = the rest; "
        "'overlap': former = the n - 1 earlier ones, current = all n; 'newest' "
        "(= 'last'): former = the n - 1 earlier ones, current = the candidate; "
        "x = (s_t, unit move), y = s_{t+1}; score 0 while n < 2",
        "dtype": "float64",
    }


def run_thought_experiment(
    policies: Sequence[str] = POLICIES,
    trials: int = 100,
    steps: int = 200,
    seed: int = 0,
    n_directions: int = 16,
    sigma: float = 1.0,
    window: int = 50,
    *,
    split: Split = "halves",
) -> dict:
    """Run the thought experiment for each policy.

    Args:
        policies: names from :data:`ALL_POLICIES` (default: the paper's four).
        trials: trials per policy (the paper: 100).
        steps: unit moves per trial (the paper: 200).
        seed: ``>= 0``; each policy draws from its own generator seeded from
            ``(seed, policy)``, so running a subset of policies gives the same
            trajectories as the full run.
        n_directions: candidate directions per step of the greedy policies.
        sigma: kernel width (Table 2: 1).
        window: the divergence window ``2 tau`` (Table 2: 50).
        split: ``"halves"`` (former = oldest ``n // 2``, the transform's
            default), ``"overlap"`` (former = the earlier transitions, current =
            all of them) or ``"newest"`` / ``"last"`` (former = the earlier
            transitions, current = the candidate one); see
            :func:`window_scores`.

    Returns:
        dict: ``{"config": resolved config, "trajectories": {policy: array [trials,
        steps + 1, 2]}, "metrics": {policy: trajectory_metrics(...)},
        "runtime_s": {policy: wall-clock seconds}}``.

    Raises:
        ValueError, TypeError: for an unknown or repeated policy, ``trials < 1``,
            ``steps < 1``, ``seed < 0``, ``n_directions < 2``, ``window < 2`` or
            ``sigma <= 0``, or an unknown ``split``.

    Examples:
        >>> r = run_thought_experiment(["random", "maxent"], trials=3, steps=20)
        >>> r["trajectories"]["maxent"].shape
        (3, 21, 2)
        >>> sorted(r["metrics"]["random"])[:2]
        ['cells_visited_mean', 'final_direction_resultant']
    """
    config = _resolve_config(
        policies, trials, steps, seed, n_directions, sigma, window, split
    )
    result: dict = {"config": config, "trajectories": {}, "metrics": {}}
    result["runtime_s"] = {}
    for policy in config["policies"]:
        generator = torch.Generator().manual_seed(_policy_seed(seed, policy))
        began = time.perf_counter()
        traj = simulate(
            policy,
            config["trials"],
            config["steps"],
            generator,
            n_directions=config["n_directions"],
            sigma=config["sigma"],
            window=config["window"],
            split=config["split"],
        )
        result["runtime_s"][policy] = time.perf_counter() - began
        result["trajectories"][policy] = traj
        result["metrics"][policy] = trajectory_metrics(traj)
    return result


def plot_fireworks(result: dict, path: str | os.PathLike) -> Path:
    """Write the "fireworks" figure: all trials overlaid, one panel per policy.

    Panels share one square extent centred on the start, so their ranges compare
    at a glance; each trial is coloured by the heading of its final displacement.
    Uses matplotlib's Agg canvas directly (no global backend switch).

    Args:
        result: what :func:`run_thought_experiment` returns.
        path: the PNG to write.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    # Optional dependency (plotting only): imported here on purpose.
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    policies = list(result["trajectories"])
    start = np.asarray(START)
    reach = max(np.abs(result["trajectories"][p] - start).max() for p in policies)
    half = 1.05 * max(float(reach), 1.0)
    fig = Figure(figsize=(4 * len(policies), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    cmap = colormaps["hsv"]
    for i, policy in enumerate(policies):
        ax = fig.add_subplot(1, len(policies), i + 1)
        traj = result["trajectories"][policy]
        disp = traj[:, -1] - start
        hue = (np.arctan2(disp[:, 1], disp[:, 0]) / (2 * np.pi)) % 1.0
        for trial, h in zip(traj, hue, strict=True):
            ax.plot(trial[:, 0], trial[:, 1], lw=0.6, alpha=0.75, color=cmap(h))
        ax.plot(*start, marker="*", color="black", ms=8, zorder=3)
        m = result["metrics"][policy]
        ax.set_title(
            f"{_LABELS[policy]}\nfinal dist {m['final_distance_mean']:.1f} "
            f"± {m['final_distance_std']:.1f}, radialness "
            f"{m['radialness_mean']:.2f}",
            fontsize=10,
        )
        ax.set_xlim(start[0] - half, start[0] + half)
        ax.set_ylim(start[1] - half, start[1] + half)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=8)
    cfg = result["config"]
    fig.suptitle(
        f"Thought experiment: {cfg['trials']} trials x {cfg['steps']} unit steps "
        f"from {tuple(START)}, sigma={cfg['sigma']:g}, 2 tau={cfg['window']}, "
        f"K={cfg['n_directions']}, seed={cfg['seed']}",
        fontsize=10,
    )
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def _prepare_out(out: Path) -> Path:
    """A fresh temporary folder beside ``out``; raises ``OSError`` with a reason."""
    if out.exists() and not out.is_dir():
        raise OSError(f"--out {out} exists and is not a folder.")
    parent = out.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=parent))
        umask = os.umask(0o022)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp's 0o700 would outlive the rename
        return tmp
    except OSError as exc:
        raise OSError(f"--out {out} is not writable: {exc}") from exc


def _finish_out(tmp: Path, out: Path) -> None:
    """Move the finished files into place: one rename, or metrics.json last."""
    if not out.exists():
        os.rename(tmp, out)
        return
    for name in _FILES:
        os.replace(tmp / name, out / name)
    tmp.rmdir()


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Command line: run the experiment, write metrics, config, timing and figure.

    ``prog`` is the name usage lines and errors start with (``maxconddiv
    thought-experiment`` when called from the ``maxconddiv`` command).

    Files are written to a hidden temporary folder beside ``--out`` and moved in
    place at the end (``metrics.json`` last), so an interrupted run leaves no
    folder that looks finished. Returns the exit code (2 for bad arguments or an
    unwritable ``--out``).
    """
    parser = argparse.ArgumentParser(
        prog=prog or "python -m torchrl_maxconddiv.experiments.thought_experiment",
        description="The MaxCondDiv paper's thought experiment (Section 4.1).",
    )
    parser.add_argument("--trials", type=int, default=100, help="trials per policy")
    parser.add_argument("--steps", type=int, default=200, help="unit moves per trial")
    parser.add_argument("--seed", type=int, default=0, help="random seed (>= 0)")
    parser.add_argument(
        "--policies",
        nargs="+",
        default=list(POLICIES),
        metavar="POLICY",
        help=f"any of {', '.join(ALL_POLICIES)} (default: {' '.join(POLICIES)})",
    )
    parser.add_argument(
        "--n-directions",
        type=int,
        default=16,
        help="candidate directions per greedy step",
    )
    parser.add_argument(
        "--sigma", type=float, default=1.0, help="kernel width (Table 2: 1)"
    )
    parser.add_argument(
        "--window", type=int, default=50, help="divergence window 2 tau (Table 2: 50)"
    )
    parser.add_argument(
        "--split",
        default="halves",
        metavar="SPLIT",
        help="former/current split of the divergence window, as "
        "MaxCondDivTransform's split: halves (default), overlap (the earlier "
        "moves against all of them) or newest, alias last (the candidate move "
        "against the earlier ones)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads during the run (default 1: the per-step "
        "tensors are small, and more threads slow them down on a busy machine; "
        "see docs/thought_experiment.md); results do not depend on it",
    )
    parser.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="output folder"
    )
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's own errors and --help
        return int(exc.code or 0)
    kwargs = {
        "policies": args.policies,
        "trials": args.trials,
        "steps": args.steps,
        "seed": args.seed,
        "n_directions": args.n_directions,
        "sigma": args.sigma,
        "window": args.window,
        "split": args.split,
    }
    try:
        _resolve_config(**kwargs)
        _check_int("--threads", args.threads, 1)
        if importlib.util.find_spec("matplotlib") is None:
            raise ValueError(
                "matplotlib is needed to draw fireworks.png: pip install matplotlib"
            )
        tmp = _prepare_out(args.out)
    except (ValueError, TypeError, OSError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    threads_before = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        result = run_thought_experiment(**kwargs)
        metrics = {
            policy: {k: round(v, 4) for k, v in m.items()}
            for policy, m in result["metrics"].items()
        }
        timing = {p: round(s, 3) for p, s in result["runtime_s"].items()}
        timing["total"] = round(sum(result["runtime_s"].values()), 3)
        timing["torch_threads"] = args.threads
        timing["cpu_count"] = os.cpu_count()
        timing["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
        timing["torch"] = torch.__version__
        _write_json(tmp / "config.json", result["config"])
        _write_json(tmp / "timing.json", timing)
        plot_fireworks(result, tmp / "fireworks.png")
        _write_json(tmp / "metrics.json", metrics)
        _finish_out(tmp, args.out)
    finally:
        torch.set_num_threads(threads_before)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    width = max(len(p) for p in metrics)
    print(f"{'policy':<{width}}  final distance  max distance  radialness  cells")
    for policy, m in metrics.items():
        print(
            f"{policy:<{width}}  {m['final_distance_mean']:7.2f} ± "
            f"{m['final_distance_std']:5.2f}  {m['max_distance_mean']:12.2f}  "
            f"{m['radialness_mean']:10.3f}  {m['cells_visited_mean']:5.1f}"
        )
    print(f"wall time {timing['total']:.2f} s ({timing['torch_threads']} threads)")
    print(f"wrote {', '.join(_FILES)} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
