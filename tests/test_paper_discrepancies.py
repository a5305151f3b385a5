"""Evidence for docs/estimator.md: how the paper's Appendix E code relates to ccsd.

The paper's code is re-expressed here in numpy float64 from its description
(Gram matrices by the |a|^2 + |b|^2 - 2ab expansion, plain exp, log2, and the
cs1/cs2 lines as Python evaluates them), not copied.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_maxconddiv import ccsd


def expansion_gram(a, b, sigma):
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2 * a @ b.T
    return np.exp(-sq / (2 * sigma**2))


def appendix_e_terms(xf, xc, yf, yc, sigma):
    k1, k2 = expansion_gram(xf, xf, sigma), expansion_gram(xc, xc, sigma)
    l1, l2 = expansion_gram(yf, yf, sigma), expansion_gram(yc, yc, sigma)
    k12, l12 = expansion_gram(xf, xc, sigma), expansion_gram(yf, yc, sigma)
    k21, l21 = k12.T, l12.T
    with np.errstate(all="ignore"):
        self1 = ((k1 * l1).sum(-1) / k1.sum(-1) ** 2).sum()
        self2 = ((k2 * l2).sum(-1) / k2.sum(-1) ** 2).sum()
        cross1 = ((k12 * l12).sum(-1) / (k1.sum(-1) * k12.sum(-1))).sum()
        cross2 = ((k21 * l21).sum(-1) / (k2.sum(-1) * k21.sum(-1))).sum()
    return self1, self2, cross1, cross2


def appendix_e_as_printed(*args):
    """cs1 and cs2 lose their '+ log2(self_term2)' line (a separate statement)."""
    self1, _self2, cross1, cross2 = appendix_e_terms(*args)
    with np.errstate(all="ignore"):
        cs1 = -2 * np.log2(cross1) + np.log2(self1)
        cs2 = -2 * np.log2(cross2) + np.log2(self1)
    return (cs1 + cs2) / 2


def appendix_e_repaired(*args):
    self1, self2, cross1, cross2 = appendix_e_terms(*args)
    cs1 = -2 * np.log2(cross1) + np.log2(self1) + np.log2(self2)
    cs2 = -2 * np.log2(cross2) + np.log2(self1) + np.log2(self2)
    return (cs1 + cs2) / 2


@pytest.fixture(params=[0, 1, 2])
def halves(request):
    rng = np.random.default_rng(request.param)
    n, dx, dy = 12, 4, 3
    xf, yf = rng.normal(size=(n, dx)), rng.normal(size=(n, dy))
    xc, yc = rng.normal(0.7, 1.2, size=(n, dx)), rng.normal(0.5, 1.0, size=(n, dy))
    return xf, xc, yf, yc


def ours(xf, xc, yf, yc, sigma):
    t = [torch.as_tensor(v) for v in (xf, yf, xc, yc)]
    return ccsd(*t, sigma=sigma).item()


def test_repaired_code_is_ccsd_in_log2(halves):
    sigma = 1.3
    expected = ours(*halves, sigma) / math.log(2)
    assert appendix_e_repaired(*halves, sigma) == pytest.approx(expected, rel=1e-9)


def test_printed_code_is_not_zero_on_identical_halves(halves):
    xf, _, yf, _ = halves
    sigma = 1.3
    assert ours(xf, xf, yf, yf, sigma) == 0.0
    printed = appendix_e_as_printed(xf, xf, yf, yf, sigma)
    self1, *_ = appendix_e_terms(xf, xf, yf, yf, sigma)
    assert printed == pytest.approx(-np.log2(self1), rel=1e-9)
    assert abs(printed) > 0.5


def test_paper_code_breaks_far_apart_where_ours_is_finite(halves):
    xf, _, yf, _ = halves
    sigma = 1.0
    xc, yc = xf + 50 * sigma, yf + 50 * sigma
    with np.errstate(all="ignore"):
        paper = appendix_e_repaired(xf, xc, yf, yc, sigma)
    assert not np.isfinite(paper)
    value = ours(xf, xc, yf, yc, sigma)
    assert math.isfinite(value) and value > 1000
