r"""The baselines' estimators as pure tensor functions: k-NN KL, CMMD, k-NN entropy.

The paper compares its conditional Cauchy-Schwarz divergence
(:func:`~torchrl_maxconddiv.ccsd`) with other ways to score a window of
transitions or a set of visited states. This module holds their maths, with
the conventions of :mod:`torchrl_maxconddiv.functional`: no TensorDict, no
module state, samples shaped ``[..., n, d]`` with leading batch dimensions.

- :func:`knn_distances`: distance from each query to its ``k``-th nearest point.
- :func:`kl_knn` and :func:`conditional_kl`: the KL divergence by the k-NN
  estimator of Wang, Kulkarni and Verdu (2009), and the conditional KL of the
  paper's eq. 10 as the difference of a joint and a marginal one. Neither is
  clipped: duplicate samples give ``inf`` or ``nan``, the instability the
  paper reports (its Fig. 13); callers count them.
- :func:`cmmd`: the conditional maximum mean discrepancy of Ren et al. (2016),
  the paper's eq. 52 with its cross term corrected (see the function).
- :func:`re3_reward` and :func:`rise_reward`: the per-sample state-entropy
  rewards of RE3 (Seo et al. 2021) and RISE (Yuan et al. 2022) from k-NN
  distances.
"""

from __future__ import annotations

import math
from numbers import Real

import torch
from torch import Tensor

from torchrl_maxconddiv.functional import (
    _check_inputs,
    _check_sigmas,
    log_gaussian_kernel,
)

__all__ = [
    "cmmd",
    "conditional_kl",
    "kl_knn",
    "knn_distances",
    "re3_reward",
    "rise_reward",
]


def knn_distances(
    query: Tensor,
    points: Tensor,
    k: int,
    *,
    mask: Tensor | None = None,
    exclude_self: bool = False,
) -> Tensor:
    """Euclidean distance from each query to its ``k``-th nearest point.

    Args:
        query: ``[..., n, d]``.
        points: ``[..., m, d]`` (leading dimensions broadcast with ``query``'s).
        k: which neighbour, ``>= 1`` (1 is the nearest).

    Keyword Args:
        mask: ``[..., m]`` booleans, the points that count (e.g. the filled
            slots of a memory). Defaults to all of them.
        exclude_self: ``query`` and ``points`` are the same set: point ``j`` is
            not a neighbour of query ``j`` (duplicates of it elsewhere are).

    Returns:
        ``[..., n]``; ``inf`` where fewer than ``k`` points count.

    Examples:
        >>> line = torch.tensor([[0.0], [1.0], [3.0], [7.0]])
        >>> knn_distances(line, line, 1, exclude_self=True)
        tensor([1., 1., 2., 4.])
        >>> knn_distances(torch.tensor([[2.0]]), line, 2)
        tensor([1.])
    """
    _check_k(k)
    if query.shape[-1] != points.shape[-1]:
        raise ValueError(
            "query and points must have the same feature size (dim -1), got "
            f"{query.shape[-1]} and {points.shape[-1]}."
        )
    dist = torch.cdist(query, points, compute_mode="donot_use_mm_for_euclid_dist")
    if exclude_self:
        if query.shape[-2] != points.shape[-2]:
            raise ValueError("exclude_self needs query and points of the same size.")
        eye = torch.eye(dist.shape[-1], dtype=torch.bool, device=dist.device)
        dist = dist.masked_fill(eye, float("inf"))
    if mask is not None:
        dist = dist.masked_fill(~mask.unsqueeze(-2), float("inf"))
    m = dist.shape[-1]
    if k > m:
        return dist.new_full(dist.shape[:-1], float("inf"))
    return dist.topk(k, dim=-1, largest=False).values[..., k - 1]


def kl_knn(p_samples: Tensor, q_samples: Tensor, k: int = 1) -> Tensor:
    r"""KL divergence :math:`D(P \| Q)` by the k-NN estimator of Wang et al. (2009).

    With :math:`n` samples :math:`u_i \sim P` and :math:`m` samples of
    :math:`Q` in :math:`d` dimensions, :math:`\rho_k(i)` the distance from
    :math:`u_i` to its ``k``-th nearest *other* sample of P and
    :math:`\nu_k(i)` the one to its ``k``-th nearest sample of Q:

    .. math::

        \hat D = \frac{d}{n} \sum_{i=1}^{n} \log \frac{\nu_k(i)}{\rho_k(i)}
                 + \log \frac{m}{n - 1}.

    Args:
        p_samples: ``[..., n, d]``, ``n >= k + 1``.
        q_samples: ``[..., m, d]``, ``m >= k``.
        k: the neighbour rank, ``>= 1``.

    Returns:
        ``[...]``. Not clipped: a sample of P repeated ``k + 1`` times gives
        ``+inf``, one that Q repeats ``k`` times ``-inf``, both ``nan``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> p = torch.randn(2000, 1, generator=g, dtype=torch.float64)
        >>> q = torch.randn(2000, 1, generator=g, dtype=torch.float64) + 1.0
        >>> abs(float(kl_knn(p, q, k=5)) - 0.5) < 0.1  # N(0, 1) vs N(1, 1): 0.5
        True
    """
    _check_k(k)
    n, m, d = p_samples.shape[-2], q_samples.shape[-2], p_samples.shape[-1]
    if n < k + 1 or m < k:
        raise ValueError(
            f"kl_knn needs at least k + 1 = {k + 1} samples of P and k = {k} of Q, "
            f"got {n} and {m}."
        )
    rho = knn_distances(p_samples, p_samples, k, exclude_self=True)
    nu = knn_distances(p_samples, q_samples, k)
    log_ratio = nu.log() - rho.log()
    return d * log_ratio.mean(-1) + math.log(m / (n - 1))


def conditional_kl(
    x_former: Tensor,
    y_former: Tensor,
    x_current: Tensor,
    y_current: Tensor,
    k: int = 1,
) -> Tensor:
    r"""Conditional KL :math:`D(P_c(y|x) \| P_f(y|x))`, the paper's eq. 10.

    The joint divergence minus the marginal one, each by :func:`kl_knn` with
    the current samples as P and the former ones as Q:
    :math:`D(P_c(x, y) \| P_f(x, y)) - D(P_c(x) \| P_f(x))`.

    Arguments are those of :func:`~torchrl_maxconddiv.ccsd` (former first),
    with the neighbour rank ``k`` instead of kernel widths; the current half
    needs ``k + 1`` samples and the former one ``k``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(20, 2, generator=g, dtype=torch.float64)
        >>> y = torch.randn(20, 1, generator=g, dtype=torch.float64)
        >>> bool(conditional_kl(x[:10], y[:10], x[10:], y[10:], k=2).isfinite())
        True
    """
    joint_f = torch.cat([x_former, y_former], -1)
    joint_c = torch.cat([x_current, y_current], -1)
    return kl_knn(joint_c, joint_f, k) - kl_knn(x_current, x_former, k)


def cmmd(
    x_former: Tensor,
    y_former: Tensor,
    x_current: Tensor,
    y_current: Tensor,
    sigma: float = 1.0,
    *,
    sigma_y: float | None = None,
    lam: float = 0.1,
) -> Tensor:
    r"""Conditional MMD of Ren et al. (2016) between ``p(y | x)`` in two sample sets.

    The squared Hilbert-Schmidt distance between the two empirical conditional
    embedding operators :math:`C = \Psi (K + \lambda I)^{-1} \Phi^\top`: with
    :math:`K` the Gaussian Gram matrices on :math:`x` (width ``sigma``),
    :math:`L` those on :math:`y` (width ``sigma_y``) and
    :math:`\tilde K = K + \lambda I`,

    .. math::

        \|C_f - C_c\|^2 =
            \mathrm{tr}(K_f \tilde K_f^{-1} L_f \tilde K_f^{-1})
          + \mathrm{tr}(K_c \tilde K_c^{-1} L_c \tilde K_c^{-1})
          - 2\, \mathrm{tr}(K_{cf} \tilde K_f^{-1} L_{fc} \tilde K_c^{-1}).

    The paper's eq. 52 writes the cross term with
    :math:`(K^{fc} + \lambda I)^{-1}`, which is neither defined for halves of
    different sizes nor the cross term of the norm; its self terms are these
    ones and its :math:`1/\tau^2` is a constant factor, left out here (multiply
    by it to get the paper's scale for two halves of ``tau``).

    Args:
        x_former, y_former, x_current, y_current: as in
            :func:`~torchrl_maxconddiv.ccsd`.
        sigma: Gaussian kernel width on ``x`` (and ``y`` unless ``sigma_y``).

    Keyword Args:
        sigma_y: kernel width on ``y``. Defaults to ``sigma``.
        lam: the ridge :math:`\lambda` added to each Gram matrix, ``> 0``.
            Defaults to 0.1.

    Returns:
        ``[...]``, zero for identical halves and ``>= 0``, up to rounding.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(8, 2, generator=g, dtype=torch.float64)
        >>> y = torch.randn(8, 1, generator=g, dtype=torch.float64)
        >>> bool(cmmd(x[:4], y[:4], x[4:], y[4:]) > 0)
        True
        >>> abs(float(cmmd(x, y, x, y))) < 1e-12
        True
    """
    xf, yf, xc, yc = _check_inputs(x_former, y_former, x_current, y_current)
    sigma_x, sigma_y = _check_sigmas(sigma, sigma_y)
    if isinstance(lam, bool) or not isinstance(lam, Real):
        raise TypeError(f"lam must be a real number, got {lam!r}.")
    if not (math.isfinite(lam) and lam > 0):
        raise ValueError(f"lam must be finite and > 0, got {lam!r}.")

    def gram(a, b, s):
        return log_gaussian_kernel(a, b, s).exp()

    def ridge_solve(k_self, right):
        eye = torch.eye(k_self.shape[-1], dtype=k_self.dtype, device=k_self.device)
        return torch.linalg.solve(k_self + lam * eye, right)

    k_f, k_c = gram(xf, xf, sigma_x), gram(xc, xc, sigma_x)
    l_f, l_c = gram(yf, yf, sigma_y), gram(yc, yc, sigma_y)
    k_cf, l_fc = gram(xc, xf, sigma_x), gram(yf, yc, sigma_y)
    # With A = K + lam I (SPD): tr(K A^-1 L A^-1) = tr((A^-1 K)(A^-1 L)), by
    # cyclicity, and tr(P Q) = sum(P * Q^T); the inverses only through solves.
    self_f = _trace_of_product(ridge_solve(k_f, k_f), ridge_solve(k_f, l_f))
    self_c = _trace_of_product(ridge_solve(k_c, k_c), ridge_solve(k_c, l_c))
    # tr(K_cf A_f^-1 L_fc A_c^-1) = tr((A_f^-1 L_fc)(A_c^-1 K_cf))
    cross = _trace_of_product(ridge_solve(k_f, l_fc), ridge_solve(k_c, k_cf))
    return self_f + self_c - 2.0 * cross


def _trace_of_product(p: Tensor, q: Tensor) -> Tensor:
    """``tr(p @ q)`` for ``[..., a, b]`` and ``[..., b, a]``, without the product."""
    return (p * q.mT).sum((-2, -1))


def re3_reward(distance: Tensor) -> Tensor:
    """RE3's per-sample reward from its k-NN distance: ``log(1 + distance)``."""
    return distance.log1p()


def rise_reward(distance: Tensor, alpha: float = 0.5) -> Tensor:
    """RISE's per-sample reward from its k-NN distance: ``distance ** (1 - alpha)``.

    ``alpha`` is the Renyi order, ``> 0`` and ``!= 1``. Defaults to 0.5.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, Real):
        raise TypeError(f"alpha must be a real number, got {alpha!r}.")
    if not (math.isfinite(alpha) and alpha > 0 and alpha != 1):
        raise ValueError(f"alpha must be finite, > 0 and != 1, got {alpha!r}.")
    return distance.pow(1.0 - alpha)


def _check_k(k: int) -> None:
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}.")
