"""The per-env FIFO window of transitions, as pure tensor functions.

A window is a tensor ``[N, 2 tau, d]`` of flattened transitions
``z = concat(s_t, a_t, s_{t+1})`` kept *right-aligned*: an env whose window holds
``n`` transitions has them, oldest first, in the last ``n`` rows. ``lengths``
(``[N]``, int64) holds each ``n``. These functions never modify their inputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["push", "window_divergence"]


def push(window: Tensor, lengths: Tensor, z: Tensor, mask: Tensor | None = None):
    """Append one transition per env, dropping the oldest one of full windows.

    Args:
        window: ``[N, W, d]``.
        lengths: ``[N]``.
        z: the new transitions, ``[N, d]``.
        mask: ``[N]`` bool, envs that took a step (default: all).

    Returns:
        ``(window, lengths)``, new tensors.
    """
    shifted = torch.cat([window[:, 1:], z.unsqueeze(1)], dim=1)
    grown = (lengths + 1).clamp_max(window.shape[1])
    if mask is None:
        return shifted, grown
    return (
        torch.where(mask[:, None, None], shifted, window),
        torch.where(mask, grown, lengths),
    )


def window_divergence(
    window: Tensor,
    lengths: Tensor,
    x_dim: int,
    divergence: Callable[..., Tensor],
    **kwargs,
) -> Tensor:
    """The divergence of each env's window: former = oldest ``n // 2``, current = rest.

    Windows with fewer than two transitions get 0. Envs are grouped by ``n`` so
    that each group is one batched call of ``divergence`` (all windows share one
    ``n`` once full).

    Args:
        window: ``[N, W, d]``; columns ``[:x_dim]`` are ``x``, the rest ``y``.
        lengths: ``[N]``.
        x_dim: size of ``x = concat(s_t, a_t)``.
        divergence: an estimator with the signature of
            :func:`torchrl_maxconddiv.ccsd`.
        **kwargs: passed to ``divergence`` (``sigma``, ``sigma_y``).

    Returns:
        ``[N]``, in the window's dtype.
    """
    out = window.new_zeros(window.shape[0])
    width = window.shape[1]
    for n in torch.unique(lengths[lengths >= 2]).tolist():
        rows = (lengths == n).nonzero().squeeze(-1)
        w = window[rows, width - n :]
        x, y = w[..., :x_dim], w[..., x_dim:]
        half = n // 2
        out[rows] = divergence(
            x[:, :half], y[:, :half], x[:, half:], y[:, half:], **kwargs
        )
    return out
