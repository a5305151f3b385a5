r"""Discretised visitation densities and the entropy-gradient rewards on them.

Pure tensor maths behind the mixture baselines (``--method msee`` and
``--method maxrenyi``): the cell of a state on a :class:`~torchrl_maxconddiv.grid.Grid`,
the cell of an action, the empirical distribution of visits, and the reward
tables a policy of the mixture is trained on.

- MSEE (Hazan et al. 2019): the gradient of the Shannon entropy of the
  mixture's state distribution :math:`p`, smoothed as in their code,
  :math:`r(c) = 1 / (p(c) + \varepsilon)` with :math:`\varepsilon =
  1/\sqrt{\#\text{cells}}` by default.
- MaxRényi (Zhang et al. 2021): the gradient of the Rényi entropy
  :math:`H_\alpha(d) = \frac{1}{1-\alpha}\log\sum_c d(c)^\alpha` of the
  state-action distribution :math:`d`,
  :math:`r(c) = \frac{\alpha}{1-\alpha}\,(d(c) + \varepsilon)^{\alpha-1} /
  \sum_{c'} d(c')^\alpha`.

Examples:
    >>> import torch
    >>> p = cell_distribution(torch.tensor([0, 0, 1, 3]), 4)
    >>> p.tolist()
    [0.5, 0.25, 0.0, 0.25]
    >>> msee_reward(p, eps=0.5).tolist()
    [1.0, 1.3333333333333333, 2.0, 1.3333333333333333]
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrl_maxconddiv.grid import Grid

__all__ = [
    "action_cells",
    "cell_distribution",
    "default_eps",
    "grid_cells",
    "grid_edges",
    "msee_reward",
    "renyi_reward",
]


def grid_edges(grid: Grid) -> list[Tensor]:
    """The inner edges of each grid dimension as float64 tensors (for
    :func:`grid_cells`; compute them once where cells are taken every step)."""
    return [torch.as_tensor(e, dtype=torch.float64) for e in grid.edges()]


def grid_cells(states: Tensor, grid: Grid, edges: list[Tensor] | None = None) -> Tensor:
    """The flat cell index of each state on ``grid``: ``[...]`` int64.

    The same cells as :func:`torchrl_maxconddiv.evaluation.cell_indices`
    (values outside a dimension's range fall in its first or last cell),
    raveled in C order over ``grid.bins``.

    Args:
        states: ``[..., D]`` states with ``D > max(grid.dims)``, finite in the
            grid's dimensions.
        grid: the grid.
        edges: :func:`grid_edges` of ``grid``, if already computed.
    """
    if states.shape[-1] <= max(grid.dims):
        raise ValueError(
            f"grid.dims {grid.dims} needs states with more than {max(grid.dims)} "
            f"dimensions, got {states.shape[-1]}."
        )
    chosen = states[..., list(grid.dims)].double()
    if not torch.isfinite(chosen).all():
        raise ValueError("states hold NaN or inf in the grid's dimensions.")
    flat = torch.zeros(states.shape[:-1], dtype=torch.int64, device=states.device)
    for k, inner in enumerate(grid_edges(grid) if edges is None else edges):
        inner = inner.to(states.device)
        index = torch.bucketize(chosen[..., k].contiguous(), inner, right=True)
        flat = flat * grid.bins[k] + index
    return flat


def action_cells(
    actions: Tensor,
    *,
    low: Tensor | None = None,
    high: Tensor | None = None,
    bins: int = 2,
) -> tuple[Tensor, int]:
    """The flat cell of each action and the number of action cells.

    One-hot actions (``low`` is ``None``): the index of the chosen action, one
    cell per action. Box actions: each dimension cut into ``bins`` equal cells
    of ``[low, high]`` (values outside fall in the first or last), raveled in
    C order: ``bins ** A`` cells.

    Args:
        actions: ``[..., A]`` actions.

    Keyword Args:
        low, high: ``[A]`` bounds of a box action space.
        bins: cells per box dimension (``>= 1``).
    """
    if low is None:
        return actions.argmax(-1), actions.shape[-1]
    if int(bins) != bins or bins < 1:
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}.")
    low = torch.as_tensor(low, dtype=torch.float64)
    high = torch.as_tensor(high, dtype=torch.float64)
    scaled = (actions.double() - low) / (high - low) * bins
    index = scaled.floor().clamp(0, bins - 1).long()
    weights = bins ** torch.arange(actions.shape[-1] - 1, -1, -1)
    return (index * weights).sum(-1), bins ** actions.shape[-1]


def cell_distribution(cells: Tensor, n_cells: int) -> Tensor:
    """The empirical distribution (float64, sums to 1) of flat cell indices."""
    if cells.numel() == 0:
        raise ValueError("cell_distribution needs at least one visit.")
    counts = torch.bincount(cells.reshape(-1), minlength=n_cells).double()
    if counts.numel() != n_cells:
        raise ValueError(f"cell index above n_cells={n_cells}.")
    return counts / counts.sum()


def default_eps(n_cells: int) -> float:
    """Hazan et al.'s smoothing of the density in the reward: ``1/sqrt(cells)``."""
    return 1.0 / math.sqrt(n_cells)


def msee_reward(p: Tensor, eps: float) -> Tensor:
    r"""MSEE's reward per cell, :math:`1 / (p + \varepsilon)` (``eps > 0``)."""
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps!r}.")
    return 1.0 / (p + eps)


def renyi_reward(p: Tensor, alpha: float, eps: float) -> Tensor:
    r"""MaxRényi's reward per cell: the gradient of :math:`H_\alpha` at ``p``,
    :math:`\frac{\alpha}{1-\alpha}(p+\varepsilon)^{\alpha-1}/\sum p^\alpha`.

    Decreasing in ``p`` for every order ``alpha > 0, != 1``.
    """
    if not (alpha > 0 and alpha != 1 and math.isfinite(alpha)):
        raise ValueError(f"alpha must be > 0 and != 1, got {alpha!r}.")
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps!r}.")
    scale = alpha / (1 - alpha) / p.pow(alpha).sum()
    return scale * (p + eps).pow(alpha - 1)
