r"""Kernel estimators of Cauchy-Schwarz divergences between two sample sets.

Pure tensor functions: no TensorDict, no module state. Each estimator takes a
*former* sample set ``(x_former, y_former)`` and a *current* one
``(x_current, y_current)``, each shaped ``[..., n, d]`` with any leading batch
dimensions (broadcast between the four inputs; the two halves may hold different
numbers of samples), and returns a tensor of the broadcast leading shape.

Every sum of kernel values is taken in the log domain (``logsumexp`` over the
log-kernels ``-||u - v||^2 / (2 sigma^2)``), so the estimators are finite for
finite inputs even when every cross-kernel entry underflows to zero, as it does
for halves 50 sigma apart. Logarithms are natural.

Reference: Proposition 2 of the MaxCondDiv paper and its derivation (Appendix
A.2, eqs. 35-46). ``docs/estimator.md`` lists where the paper's formulas
disagree with one another and which one is implemented here.
"""

from __future__ import annotations

import math
from numbers import Real

import torch
from torch import Tensor

__all__ = ["ccsd", "joint_csd", "kernel_share", "log_gaussian_kernel", "logsumexp"]

# exp() of arguments below about -708 (float64) underflows, and on common CPUs an
# underflowing exp is much slower per element than a normal one.
# logsumexp clamps exp arguments at EXP_MIN relative to the largest term: each
# clamped term then counts exp(-700) ~ 1e-304 of the largest instead of less, so
# a sum of n terms moves by at most n * 1e-304 relative.
EXP_MIN = -700.0


def log_gaussian_kernel(a: Tensor, b: Tensor, sigma: float) -> Tensor:
    """Log of the Gaussian Gram matrix, ``-||a_j - b_i||^2 / (2 sigma^2)``.

    Args:
        a: points ``[..., n, d]``.
        b: points ``[..., m, d]`` (leading dimensions broadcast with ``a``'s).
        sigma: kernel width, ``> 0``.

    Returns:
        ``[..., n, m]``: entry ``(j, i)`` is the log-kernel between ``a_j`` and ``b_i``.

    Entries are floored at ``finfo.min / 64`` instead of overflowing to ``-inf``
    (points more than ~1e19 sigma apart in float32), so that the estimators below
    stay finite for every finite input.

    Distances are computed pair by pair, never through the expansion
    ``|a|^2 + |b|^2 - 2 a.b``: this costs a little speed but has no cancellation
    error far from the origin, and gives bit-identical blocks for identical inputs
    (so a divergence between identical halves is exactly zero).

    Examples:
        >>> a = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
        >>> b = torch.tensor([[0.0, 1.0]])
        >>> log_gaussian_kernel(a, b, sigma=1.0)
        tensor([[-0.5000],
                [-9.0000]])
    """
    dist = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
    log_k = dist.square().mul(-0.5 / sigma**2)
    # Beyond ~1e19 sigma (float32) the square overflows to -inf, and -inf - -inf
    # would give NaN downstream: floor at a finite value (exp of it is 0 anyway).
    return log_k.clamp_min(torch.finfo(log_k.dtype).min / 64)


def kernel_share(x: Tensor, sigma: float, threshold: float = 1e-3) -> Tensor:
    """The share of off-diagonal Gaussian kernel entries above ``threshold``.

    For samples ``x`` ``[..., n, d]`` (``n >= 2``): the fraction of the
    ``n (n - 1)`` pairs ``i != j`` with ``exp(-||x_i - x_j||^2 / (2 sigma^2))
    > threshold``, per leading index. It says which regime a window is in:
    near 0, every sample is isolated at this ``sigma`` (each kernel sum is its
    own diagonal term, and the CS estimators degrade to nearest-neighbour
    distances); near 1, the kernel barely tells samples apart.

    Examples:
        >>> x = torch.tensor([[0.0], [0.1], [10.0]])
        >>> kernel_share(x, sigma=1.0)  # only the pair (0, 0.1) is close
        tensor(0.3333)
    """
    if x.shape[-2] < 2:
        raise ValueError(
            f"kernel_share needs n >= 2 samples, got shape {tuple(x.shape)}."
        )
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must lie in (0, 1), got {threshold!r}.")
    n = x.shape[-2]
    close = log_gaussian_kernel(x, x, sigma) > math.log(threshold)
    off = close.sum((-2, -1)) - n  # the diagonal entries are exp(0) = 1
    return off.to(x.dtype if x.is_floating_point() else torch.float32) / (n * (n - 1))


def logsumexp(values: Tensor, dim: int = -1, mask: Tensor | None = None) -> Tensor:
    """``log(sum(exp(values)))`` over ``dim``, optionally over ``mask`` only.

    Like :func:`torch.logsumexp` but with exp arguments clamped at ``EXP_MIN``
    relative to the maximum (see above), which keeps it on the fast path of
    ``exp``. Entries outside ``mask`` are ignored; with none left the result is
    ``-inf``.

    Examples:
        >>> v = torch.tensor([0.0, -1e6, 1.0])
        >>> logsumexp(v)
        tensor(1.3133)
        >>> logsumexp(v, mask=torch.tensor([False, True, False]))
        tensor(-1000000.)
    """
    if mask is None:
        top = values.amax(dim, keepdim=True)
        total = (values - top).clamp_min(EXP_MIN).exp().sum(dim)
        return total.log() + top.squeeze(dim)
    top = values.masked_fill(~mask, float("-inf")).amax(dim, keepdim=True)
    top = top.clamp_min(torch.finfo(values.dtype).min)  # nothing left: no -inf - -inf
    terms = (values - top).clamp_min(EXP_MIN).exp()
    total = torch.where(mask, terms, 0.0).sum(dim)
    return torch.where(total > 0, total.log() + top.squeeze(dim), float("-inf"))


def ccsd(
    x_former: Tensor,
    y_former: Tensor,
    x_current: Tensor,
    y_current: Tensor,
    sigma: float = 1.0,
    *,
    sigma_y: float | None = None,
) -> Tensor:
    r"""Conditional Cauchy-Schwarz divergence between ``p(y | x)`` in two sample sets.

    With :math:`K` the Gaussian Gram matrix on :math:`x` (width ``sigma``),
    :math:`L` the one on :math:`y` (width ``sigma_y``, default ``sigma``), F the
    former and C the current samples:

    .. math::

        S_f &= \sum_{j \in F} \frac{\sum_{i \in F} K_{ji} L_{ji}}
                                   {(\sum_{i \in F} K_{ji})^2}, \qquad
        S_c = \text{likewise over } C, \\
        X_{fc} &= \sum_{j \in F} \frac{\sum_{i \in C} K_{ji} L_{ji}}
                     {\sum_{i \in F} K_{ji} \, \sum_{i \in C} K_{ji}}, \qquad
        X_{cf} = \sum_{j \in C} \frac{\sum_{i \in F} K_{ji} L_{ji}}
                     {\sum_{i \in C} K_{ji} \, \sum_{i \in F} K_{ji}}, \\
        D &= (\log S_f - \log X_{fc}) + (\log S_c - \log X_{cf}).

    :math:`X_{fc}` and :math:`X_{cf}` are the two sample estimates (over the former
    and over the current samples) of the cross term
    :math:`\int p(x,y) q(x,y) / (p(x) q(x))`, so :math:`D` is the paper's
    eq. 12 with one of them in each of its two ``-log`` terms. Sample-count factors
    and the kernels' normalising constants cancel exactly, which is why
    ``n_former`` and ``n_current`` may differ.

    In MaxCondDiv, ``x = concat(s_t, a_t)`` and ``y = s_{t+1}``.

    Args:
        x_former: conditioning variable of the former samples, ``[..., n_f, d_x]``.
        y_former: conditioned variable of the former samples, ``[..., n_f, d_y]``.
        x_current: conditioning variable of the current samples, ``[..., n_c, d_x]``.
        y_current: conditioned variable of the current samples, ``[..., n_c, d_y]``.
        sigma: Gaussian kernel width on ``x`` (and on ``y`` unless ``sigma_y``).

    Keyword Args:
        sigma_y: kernel width on ``y``. Defaults to ``sigma``.

    Returns:
        The divergence, shaped like the broadcast leading dimensions. It is zero
        for identical halves, symmetric in (former, current) and invariant to
        permutations within a half. It is not guaranteed non-negative: it is an
        estimate.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(2, 8, 3, generator=g)
        >>> y = torch.randn(2, 8, 2, generator=g)
        >>> ccsd(x[:, :4], y[:, :4], x[:, 4:], y[:, 4:]).shape
        torch.Size([2])
        >>> ccsd(x, y, x, y)
        tensor([0., 0.])
    """
    xf, yf, xc, yc = _check_inputs(x_former, y_former, x_current, y_current)
    sigma_x, sigma_y = _check_sigmas(sigma, sigma_y)

    # The six log-Gram matrices of the paper (cf is the transpose of fc).
    lk_ff = log_gaussian_kernel(xf, xf, sigma_x)
    lk_cc = log_gaussian_kernel(xc, xc, sigma_x)
    lk_fc = log_gaussian_kernel(xf, xc, sigma_x)
    lkl_ff = lk_ff + log_gaussian_kernel(yf, yf, sigma_y)
    lkl_cc = lk_cc + log_gaussian_kernel(yc, yc, sigma_y)
    lkl_fc = lk_fc + log_gaussian_kernel(yf, yc, sigma_y)
    lk_cf = lk_fc.mT.contiguous()
    lkl_cf = lkl_fc.mT.contiguous()

    # Row sums (over i) for every row j, in log space.
    k_ff, k_fc = logsumexp(lk_ff), logsumexp(lk_fc)  # rows j in F
    k_cc, k_cf = logsumexp(lk_cc), logsumexp(lk_cf)  # rows j in C

    # The same expression shape for the self and the cross terms, so that
    # identical halves cancel bit for bit.
    log_s_f = logsumexp(logsumexp(lkl_ff) - k_ff - k_ff)
    log_s_c = logsumexp(logsumexp(lkl_cc) - k_cc - k_cc)
    log_x_fc = logsumexp(logsumexp(lkl_fc) - k_ff - k_fc)
    log_x_cf = logsumexp(logsumexp(lkl_cf) - k_cc - k_cf)
    return (log_s_f - log_x_fc) + (log_s_c - log_x_cf)


def joint_csd(
    x_former: Tensor,
    y_former: Tensor,
    x_current: Tensor,
    y_current: Tensor,
    sigma: float = 1.0,
    *,
    sigma_y: float | None = None,
) -> Tensor:
    r"""Cauchy-Schwarz divergence between the *joint* densities ``p(x, y)`` of two sets.

    The MaxJDiv ablation of the paper, :math:`D_{CS}(P_f(s', s, a); P_c(s', s, a))`.
    With :math:`G = K \odot L` the Gaussian Gram matrix on ``(x, y)``:

    .. math::

        D = \log \sum_{j,i \in F} G_{ji} + \log \sum_{j,i \in C} G_{ji}
            - 2 \log \sum_{j \in F, i \in C} G_{ji},

    the plug-in estimate of :math:`-2\log\int pq + \log\int p^2 + \log\int q^2`.
    This is the same scale as :func:`ccsd` (the paper's eq. 7 and 12), i.e. twice
    the :math:`-\frac12 \log` form of its eq. 5. Sample counts and kernel
    constants cancel, so the halves may differ in size.

    Arguments are those of :func:`ccsd`.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x, y = torch.randn(6, 3, generator=g), torch.randn(6, 2, generator=g)
        >>> joint_csd(x[:3], y[:3], x[3:], y[3:]) > 0
        tensor(True)
        >>> joint_csd(x, y, x, y)
        tensor(0.)
    """
    xf, yf, xc, yc = _check_inputs(x_former, y_former, x_current, y_current)
    sigma_x, sigma_y = _check_sigmas(sigma, sigma_y)
    lg_ff = log_gaussian_kernel(xf, xf, sigma_x) + log_gaussian_kernel(yf, yf, sigma_y)
    lg_cc = log_gaussian_kernel(xc, xc, sigma_x) + log_gaussian_kernel(yc, yc, sigma_y)
    lg_fc = log_gaussian_kernel(xf, xc, sigma_x) + log_gaussian_kernel(yf, yc, sigma_y)
    self_f = logsumexp(lg_ff.flatten(-2))
    self_c = logsumexp(lg_cc.flatten(-2))
    cross = logsumexp(lg_fc.flatten(-2))
    return (self_f - cross) + (self_c - cross)


def _check_sigmas(sigma: float, sigma_y: float | None) -> tuple[float, float]:
    if sigma_y is None:
        sigma_y = sigma
    for name, value in (("sigma", sigma), ("sigma_y", sigma_y)):
        if isinstance(value, bool) or not isinstance(value, Real):
            raise TypeError(f"{name} must be a real number, got {value!r}.")
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}.")
    return float(sigma), float(sigma_y)


def _check_inputs(
    x_former: Tensor, y_former: Tensor, x_current: Tensor, y_current: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    named = {
        "x_former": x_former,
        "y_former": y_former,
        "x_current": x_current,
        "y_current": y_current,
    }
    for name, value in named.items():
        if not isinstance(value, Tensor):
            raise TypeError(
                f"{name} must be a torch.Tensor, got {type(value).__name__}."
            )
        if value.ndim < 2:
            raise ValueError(
                f"{name} must be shaped [..., n, d], got shape {tuple(value.shape)}."
            )
        if not value.is_floating_point():
            raise TypeError(
                f"{name} must have a floating dtype, got {value.dtype}; cast it with "
                ".float() first."
            )
        if value.shape[-2] < 1 or value.shape[-1] < 1:
            raise ValueError(
                f"{name} must hold at least one sample of at least one feature, "
                f"got shape {tuple(value.shape)}."
            )
    for half in ("former", "current"):
        nx, ny = named[f"x_{half}"].shape[-2], named[f"y_{half}"].shape[-2]
        if nx != ny:
            raise ValueError(
                f"x_{half} and y_{half} must hold the same number of samples "
                f"(dim -2), got {nx} and {ny}."
            )
    for var in ("x", "y"):
        df, dc = named[f"{var}_former"].shape[-1], named[f"{var}_current"].shape[-1]
        if df != dc:
            raise ValueError(
                f"{var}_former and {var}_current must have the same feature size "
                f"(dim -1), got {df} and {dc}."
            )
    dtype = x_former.dtype
    for value in named.values():
        dtype = torch.promote_types(dtype, value.dtype)
    return tuple(value.to(dtype) for value in named.values())
