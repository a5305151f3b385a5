"""The per-env FIFO window of transitions, as pure tensor functions.

A window is a tensor ``[N, 2 tau, d]`` of flattened transitions
``z = concat(s_t, a_t, s_{t+1})``, *left-aligned*: an env whose window holds
``n`` transitions has them, oldest first, in the first ``n`` rows (see
:func:`torchrl_maxconddiv.incremental.window_view`). ``lengths`` (``[N]``, int64)
holds each ``n``. These functions never modify their inputs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor

__all__ = ["SPLITS", "Split", "check_split", "split_bounds", "window_divergence"]

#: How a window of ``n`` transitions is cut into former and current (see
#: :func:`split_bounds`).
SPLITS: tuple[str, ...] = ("halves", "overlap", "newest")
Split = Literal["halves", "overlap", "newest"]


def check_split(split: object) -> str:
    """``split`` if it is one of :data:`SPLITS`; a :class:`ValueError` otherwise."""
    if not isinstance(split, str) or split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}.")
    return split


def split_bounds(n: int, split: Split = "halves") -> tuple[int, int]:
    """Where a window of ``n >= 2`` transitions, oldest first, is cut.

    Returns ``(n_former, current_start)``: former = transitions
    ``[0, n_former)``, current = ``[current_start, n)``.

    - ``"halves"``: former = the oldest ``n // 2``, current = the rest (the
      paper's Proposition 2, ``tau`` and ``tau`` once the window is full);
    - ``"overlap"``: former = the oldest ``n - 1``, current = all ``n`` (the
      overlapping fractions of the paper's Fig. 1 caption, "consistent with
      Storck et al.");
    - ``"newest"``: former = the oldest ``n - 1``, current = the newest one
      alone.

    Former is never empty and never holds the newest transition.

    Examples:
        >>> [split_bounds(5, s) for s in SPLITS]
        [(2, 2), (4, 0), (4, 4)]
    """
    if check_split(split) == "halves":
        return n // 2, n // 2
    return n - 1, (0 if split == "overlap" else n - 1)


def window_divergence(
    window: Tensor,
    lengths: Tensor,
    x_dim: int,
    divergence: Callable[..., Tensor],
    *,
    split: Split = "halves",
    **kwargs,
) -> Tensor:
    """The divergence between the former and current parts of each env's window.

    With ``split="halves"`` (the default) former = the oldest ``n // 2``
    transitions and current = the rest; see :func:`split_bounds` for the
    others. Windows with fewer than two transitions get 0. Envs are grouped by ``n`` so
    that each group is one batched call of ``divergence`` (all windows share one
    ``n`` once full).

    Args:
        window (Tensor): ``[N, W, d]``, left-aligned; columns ``[:x_dim]`` are
            ``x``, the rest ``y``.
        lengths (Tensor): ``[N]``, int64.
        x_dim (int): size of ``x = concat(s_t, a_t)``.
        divergence (Callable): an estimator with the signature of
            :func:`torchrl_maxconddiv.ccsd`, ``divergence(x_f, y_f, x_c, y_c,
            **kwargs)``.
        split (str): ``"halves"``, ``"overlap"`` or ``"newest"``
            (:func:`split_bounds`). Defaults to ``"halves"``.
        **kwargs: passed to ``divergence`` (e.g. ``sigma``, ``sigma_y``).

    Returns:
        ``[N]``, in the window's dtype.

    Examples:
        >>> from torchrl_maxconddiv import ccsd
        >>> window = torch.randn(2, 6, 5, dtype=torch.float64)
        >>> lengths = torch.tensor([6, 1])
        >>> reward = window_divergence(window, lengths, 3, ccsd, sigma=1.0)
        >>> bool(reward[0] == ccsd(*window[0, :3].split([3, 2], -1),
        ...                        *window[0, 3:].split([3, 2], -1)))
        True
        >>> float(reward[1])
        0.0
    """
    check_split(split)  # also for a batch of windows below two transitions
    out = window.new_zeros(window.shape[0])
    for n in torch.unique(lengths[lengths >= 2]).tolist():
        rows = (lengths == n).nonzero().squeeze(-1)
        w = window[rows, :n]
        x, y = w[..., :x_dim], w[..., x_dim:]
        n_former, first = split_bounds(n, split)
        out[rows] = divergence(
            x[:, :n_former], y[:, :n_former], x[:, first:], y[:, first:], **kwargs
        )
    return out


def ring_push(
    window: Tensor,
    anchor: Tensor,
    start: Tensor,
    length: Tensor,
    z: Tensor,
    active: Tensor | None = None,
) -> None:
    """Appends ``z`` (``[N, d]``) to ring-buffer windows, in place.

    The layout of :class:`~torchrl_maxconddiv.incremental.SlidingState`:
    ``window`` ``[N, d, W]`` holds each transition minus ``anchor`` ``[N, d]``
    (the first transition of the episode), ``start`` ``[N]`` is the slot of the
    oldest one and ``length`` ``[N]`` their number; beyond ``W`` the oldest is
    dropped. Envs outside ``active`` (``[N]`` bool) are left as they are. The
    same arithmetic as the incremental step's push, so that both hold the same
    numbers.

    Examples:
        >>> window, anchor = torch.zeros(1, 2, 3), torch.zeros(1, 2)
        >>> start = torch.zeros(1, dtype=torch.long)
        >>> length = torch.zeros(1, dtype=torch.long)
        >>> for t in range(4):
        ...     ring_push(window, anchor, start, length, torch.full((1, 2), float(t)))
        >>> ring_view(window, anchor, start, length)[0][0, :, 0].tolist()
        [1.0, 2.0, 3.0]
    """
    width = window.shape[-1]
    z = z.to(window.dtype)
    if active is None:
        active = torch.ones_like(length, dtype=torch.bool)
    full = active & (length == width)
    length_1 = length - full.long()
    start_1 = (start + full.long()) % width
    anchor.copy_(torch.where((active & (length_1 == 0))[:, None], z, anchor))
    slot_p = (start_1 + length_1) % width
    row_p = slot_p[:, None, None].expand(-1, window.shape[1], 1)
    kept = window.gather(2, row_p)[..., 0]
    window.scatter_(2, row_p, torch.where(active[:, None], z - anchor, kept)[..., None])
    start.copy_(start_1)
    length.copy_(length_1 + active.long())


def ring_view(
    window: Tensor, anchor: Tensor, start: Tensor, length: Tensor
) -> tuple[Tensor, Tensor]:
    """The ring-buffer windows oldest-first, ``[N, W, d]`` (left-aligned, see
    :func:`window_divergence`), and their lengths."""
    dim, width = window.shape[1:]
    slots = (start[:, None] + torch.arange(width, device=start.device)) % width
    index = slots[:, None].expand(-1, dim, -1)
    return window.gather(2, index).mT + anchor[:, None], length
