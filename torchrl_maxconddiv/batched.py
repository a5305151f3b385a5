r"""CCSD rewards of whole trajectory batches ``[B, T]`` at once.

Every step ``t`` of every row ``b`` gets the divergence of its own window (the
last ``<= 2 tau`` transitions of its episode ending at ``t``), exactly as the
per-step transform computes it, but all windows are evaluated together: the
windows are a strided view (``unfold``) of the trajectory, their validity and
former/current split are masks, and the estimator is a masked log-domain
version of :func:`torchrl_maxconddiv.ccsd`. This costs O(T (2 tau)^2 d), more
arithmetic than the incremental path, but has no sequential dependency over
time: it is the form that fills a GPU.

A :class:`Carry` holds each row's last ``2 tau - 1`` transitions of the current
episode, so that consecutive batches of the same envs give the same rewards as
one long batch (and as the env-side transform).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from torchrl_maxconddiv.functional import log_gaussian_kernel, logsumexp

__all__ = ["Carry", "masked_ccsd", "trajectory_ccsd"]


class Carry(NamedTuple):
    """The end of the previous batch, per row.

    Attributes:
        history: ``[B, 2 tau - 1, d]``, right-aligned: the last ``length`` rows
            are the most recent transitions of the current episode.
        length: ``[B]`` how many of them are valid.
    """

    history: Tensor
    length: Tensor


def masked_ccsd(
    x: Tensor,
    y: Tensor,
    former: Tensor,
    current: Tensor,
    sigma: float,
    sigma_y: float | None = None,
) -> Tensor:
    """:func:`~torchrl_maxconddiv.ccsd` between the masked halves of windows.

    Args:
        x: ``[..., W, d_x]``; y: ``[..., W, d_y]``.
        former: ``[..., W]`` bool, the former samples of each window.
        current: ``[..., W]`` bool, the current ones (disjoint from ``former``).
        sigma, sigma_y: kernel widths (``sigma_y`` defaults to ``sigma``).

    Returns:
        ``[...]``; windows with an empty half get 0.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x, y = torch.randn(6, 3, generator=g), torch.randn(6, 2, generator=g)
        >>> f = torch.tensor([True, True, False, False, False, False])
        >>> c = torch.tensor([False, False, True, True, True, False])
        >>> from torchrl_maxconddiv import ccsd
        >>> expected = ccsd(x[:2], y[:2], x[2:5], y[2:5])
        >>> torch.allclose(masked_ccsd(x, y, f, c, 1.0), expected)
        True
    """
    sigma_y = sigma if sigma_y is None else sigma_y
    log_k = log_gaussian_kernel(x, x, sigma)
    log_kl = log_k + log_gaussian_kernel(y, y, sigma_y)

    def row_sums(values: Tensor, columns: Tensor) -> Tensor:
        return logsumexp(values, -1, columns[..., None, :].expand_as(values))

    a_f, a_c = row_sums(log_k, former), row_sums(log_k, current)
    b_f, b_c = row_sums(log_kl, former), row_sums(log_kl, current)

    def over(values: Tensor, rows: Tensor) -> Tensor:
        return logsumexp(values, -1, rows)

    reward = (over(b_f - a_f - a_f, former) - over(b_c - a_f - a_c, former)) + (
        over(b_c - a_c - a_c, current) - over(b_f - a_c - a_f, current)
    )
    ok = former.any(-1) & current.any(-1)
    return torch.where(ok, reward, torch.zeros_like(reward))


def trajectory_ccsd(
    z: Tensor,
    done: Tensor,
    x_dim: int,
    tau: int,
    sigma: float,
    sigma_y: float | None = None,
    *,
    carry: Carry | None = None,
    max_windows: int = 64,
) -> tuple[Tensor, Carry]:
    """MaxCondDiv rewards of trajectories ``z`` ``[B, T, d]`` with ``done`` ``[B, T]``.

    Args:
        z: transitions ``concat(s_t, a_t, s_{t+1})``.
        done: whether the episode ended at each step (the window is emptied after).
        x_dim: size of ``x = concat(s_t, a_t)``.
        tau, sigma, sigma_y: as in :class:`~torchrl_maxconddiv.MaxCondDivTransform`.

    Keyword Args:
        carry: the :class:`Carry` returned for the previous batch of the same
            rows (default: every row starts with an empty window).
        max_windows: how many windows are evaluated per kernel call (memory:
            ``max_windows * (2 tau)^2`` numbers per temporary).

    Returns:
        ``(reward [B, T], carry)``.
    """
    n_rows, t_len, dim = z.shape
    width = 2 * tau
    if carry is None:
        carry = Carry(
            z.new_zeros(n_rows, width - 1, dim),
            torch.zeros(n_rows, dtype=torch.long, device=z.device),
        )
    seq = torch.cat([carry.history.to(z.dtype), z], 1)  # [B, W - 1 + T, d]
    windows = seq.unfold(1, width, 1).transpose(-1, -2)  # [B, T, W, d], a view

    # n_t: transitions in the window at step t.
    steps = torch.arange(t_len, device=z.device)
    starts = torch.zeros_like(done)
    starts[:, 1:] = done[:, :-1]  # an episode starts after a done
    last_start = torch.where(starts, steps, torch.full_like(steps, -1)).cummax(1).values
    length = torch.where(
        last_start >= 0, steps - last_start + 1, carry.length[:, None] + steps + 1
    ).clamp_max(width)
    slot = torch.arange(width, device=z.device)
    first = width - length[..., None]  # oldest valid slot of each window
    former = (slot >= first) & (slot < first + length[..., None] // 2)
    current = slot >= first + length[..., None] // 2

    flat_w = windows.reshape(-1, width, dim)
    flat_f, flat_c = former.reshape(-1, width), current.reshape(-1, width)
    reward = torch.cat(
        [
            masked_ccsd(
                flat_w[i : i + max_windows, :, :x_dim],
                flat_w[i : i + max_windows, :, x_dim:],
                flat_f[i : i + max_windows],
                flat_c[i : i + max_windows],
                sigma,
                sigma_y,
            )
            for i in range(0, flat_w.shape[0], max_windows)
        ]
    ).reshape(n_rows, t_len)

    kept = torch.where(
        done[:, -1], torch.zeros_like(length[:, -1]), length[:, -1].clamp_max(width - 1)
    )
    return reward, Carry(seq[:, -(width - 1) :].clone(), kept)
