"""A faithful re-implementation of the paper's CCSD code (its Appendix E), for timing.

Re-expressed from the paper's description: numpy windows converted to float64
torch tensors, eight Gram matrices by the ``|a|^2 + |b|^2 - 2 a b^T`` expansion
with ``repeat``, plain ``exp`` and sums, ``log2``, one env at a time. The
``cs1``/``cs2`` line break is repaired (all four terms summed) so that the value
is the divergence: that costs the same.
"""

from __future__ import annotations

import numpy as np
import torch


def gaussian_matrix(a: torch.Tensor, b: torch.Tensor, sigma: float) -> torch.Tensor:
    na = (a * a).sum(-1).unsqueeze(-1).repeat(1, b.shape[0])
    nb = (b * b).sum(-1).unsqueeze(-1).T.repeat(a.shape[0], 1)
    return torch.exp(-(na + nb - 2 * a @ b.T) / 2 / sigma**2)


def paper_ccsd(x1, x2, y1, y2, sigma: float = 1.0) -> float:
    x1, x2, y1, y2 = (torch.tensor(v) for v in (x1, x2, y1, y2))
    k1, k2 = gaussian_matrix(x1, x1, sigma), gaussian_matrix(x2, x2, sigma)
    l1, l2 = gaussian_matrix(y1, y1, sigma), gaussian_matrix(y2, y2, sigma)
    k12, l12 = gaussian_matrix(x1, x2, sigma), gaussian_matrix(y1, y2, sigma)
    k21, l21 = gaussian_matrix(x2, x1, sigma), gaussian_matrix(y2, y1, sigma)
    self1 = ((k1 * l1).sum(-1) / k1.sum(-1) ** 2).sum(0)
    self2 = ((k2 * l2).sum(-1) / k2.sum(-1) ** 2).sum(0)
    cross1 = ((k12 * l12).sum(-1) / (k1.sum(-1) * k12.sum(-1))).sum(0)
    cross2 = ((k21 * l21).sum(-1) / (k2.sum(-1) * k21.sum(-1))).sum(0)
    both = torch.log2(self1) + torch.log2(self2)
    cs1 = -2 * torch.log2(cross1) + both
    cs2 = -2 * torch.log2(cross2) + both
    return ((cs1 + cs2) / 2).item()


def paper_step(windows_x: np.ndarray, windows_y: np.ndarray, sigma: float) -> list:
    """One env-step for B envs: the paper's estimator on each full window."""
    half = windows_x.shape[1] // 2
    return [
        paper_ccsd(wx[:half], wx[half:], wy[:half], wy[half:], sigma)
        for wx, wy in zip(windows_x, windows_y, strict=True)
    ]
