"""The per-env FIFO window of transitions, as pure tensor functions.

A window is a tensor ``[N, 2 tau, d]`` of flattened transitions
``z = concat(s_t, a_t, s_{t+1})``, *left-aligned*: an env whose window holds
``n`` transitions has them, oldest first, in the first ``n`` rows (see
:func:`torchrl_maxconddiv.incremental.window_view`). ``lengths`` (``[N]``, int64)
holds each ``n``. These functions never modify their inputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["window_divergence"]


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
    for n in torch.unique(lengths[lengths >= 2]).tolist():
        rows = (lengths == n).nonzero().squeeze(-1)
        w = window[rows, :n]
        x, y = w[..., :x_dim], w[..., x_dim:]
        half = n // 2
        out[rows] = divergence(
            x[:, :half], y[:, :half], x[:, half:], y[:, half:], **kwargs
        )
    return out
