"""The baselines' estimators against plain float64 formulas written here."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_maxconddiv.estimators import (
    cmmd,
    conditional_kl,
    kl_knn,
    knn_distances,
    re3_reward,
    rise_reward,
)


def kth_distance_reference(query, points, k, exclude_self=False):
    """Sorts the distances of each query by a plain loop."""
    out = []
    for j, q in enumerate(query):
        dists = sorted(
            math.dist(q, p)
            for i, p in enumerate(points)
            if not (exclude_self and i == j)
        )
        out.append(dists[k - 1] if len(dists) >= k else math.inf)
    return np.array(out)


def kl_reference(p, q, k):
    """Wang, Kulkarni and Verdu (2009), eq. (5), by plain loops."""
    n, m, d = len(p), len(q), p.shape[1]
    rho = kth_distance_reference(p, p, k, exclude_self=True)
    nu = kth_distance_reference(p, q, k)
    return d / n * sum(math.log(nu[i] / rho[i]) for i in range(n)) + math.log(
        m / (n - 1)
    )


def gaussian_gram(a, b, sigma):
    return np.array(
        [[math.exp(-(math.dist(u, v) ** 2) / (2 * sigma**2)) for v in b] for u in a]
    )


def cmmd_reference(xf, yf, xc, yc, sigma, sigma_y, lam):
    """Ren et al. (2016): ||C_f - C_c||^2_HS, explicit inverses."""
    kf, kc = gaussian_gram(xf, xf, sigma), gaussian_gram(xc, xc, sigma)
    lf, lc = gaussian_gram(yf, yf, sigma_y), gaussian_gram(yc, yc, sigma_y)
    kcf, lfc = gaussian_gram(xc, xf, sigma), gaussian_gram(yf, yc, sigma_y)
    af = np.linalg.inv(kf + lam * np.eye(len(xf)))
    ac = np.linalg.inv(kc + lam * np.eye(len(xc)))
    return (
        np.trace(kf @ af @ lf @ af)
        + np.trace(kc @ ac @ lc @ ac)
        - 2 * np.trace(kcf @ af @ lfc @ ac)
    )


def randn(*shape, seed):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=gen, dtype=torch.float64)


class TestKnnDistances:
    def test_points_on_a_line(self):
        line = torch.tensor([[0.0], [1.0], [3.0], [7.0], [7.0]])
        own = knn_distances(line, line, 1, exclude_self=True)
        assert own.tolist() == [1.0, 1.0, 2.0, 0.0, 0.0]  # the duplicate counts
        second = knn_distances(line, line, 2, exclude_self=True)
        assert second.tolist() == [3.0, 2.0, 3.0, 4.0, 4.0]
        query = torch.tensor([[2.0], [10.0]])
        assert knn_distances(query, line, 3).tolist() == [2.0, 7.0]

    def test_mask_and_too_few_points(self):
        line = torch.tensor([[0.0], [1.0], [3.0]])
        mask = torch.tensor([True, False, True])
        got = knn_distances(torch.tensor([[0.9]]), line, 1, mask=mask)
        assert got.tolist() == pytest.approx([0.9])
        assert knn_distances(torch.tensor([[0.9]]), line, 3, mask=mask).isinf().all()
        assert knn_distances(torch.tensor([[0.9]]), line, 4).isinf().all()

    @settings(max_examples=30, deadline=None)
    @given(
        n=st.integers(1, 9),
        m=st.integers(1, 9),
        d=st.integers(1, 4),
        k=st.integers(1, 4),
        same=st.booleans(),
        seed=st.integers(0, 2**16),
    )
    def test_equals_the_sorted_loop(self, n, m, d, k, same, seed):
        query = randn(n, d, seed=seed)
        points = query if same else randn(m, d, seed=seed + 1)
        got = knn_distances(query, points, k, exclude_self=same)
        expected = kth_distance_reference(query.numpy(), points.numpy(), k, same)
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)

    def test_batch_dims(self):
        query, points = randn(3, 5, 2, seed=0), randn(3, 7, 2, seed=1)
        got = knn_distances(query, points, 2)
        for b in range(3):
            expected = kth_distance_reference(query[b].numpy(), points[b].numpy(), 2)
            np.testing.assert_allclose(got[b].numpy(), expected, rtol=1e-12)

    @pytest.mark.parametrize("k", [0, -1, 1.5, True])
    def test_bad_k(self, k):
        with pytest.raises(ValueError, match="k must be an integer"):
            knn_distances(randn(3, 2, seed=0), randn(3, 2, seed=1), k)

    def test_feature_size_mismatch(self):
        with pytest.raises(ValueError, match="feature size"):
            knn_distances(randn(3, 2, seed=0), randn(3, 3, seed=1), 1)


class TestKlKnn:
    @settings(max_examples=25, deadline=None)
    @given(
        n=st.integers(3, 12),
        m=st.integers(3, 12),
        d=st.integers(1, 3),
        k=st.integers(1, 2),
        seed=st.integers(0, 2**16),
    )
    def test_equals_the_plain_formula(self, n, m, d, k, seed):
        p, q = randn(n, d, seed=seed), randn(m, d, seed=seed + 1) + 0.5
        expected = kl_reference(p.numpy(), q.numpy(), k)
        assert abs(expected) > 1e-6
        torch.testing.assert_close(
            kl_knn(p, q, k),
            torch.tensor(expected, dtype=torch.float64),
            rtol=1e-10,
            atol=0,
        )

    def test_two_gaussians(self):
        # N(0, 1) vs N(1, 1) in 2-d with unit covariance: KL = |mu|^2 / 2 = 1
        p = randn(3000, 2, seed=0)
        q = randn(3000, 2, seed=1) + torch.tensor([1.0, 1.0], dtype=torch.float64)
        assert float(kl_knn(p, q, k=5)) == pytest.approx(1.0, abs=0.1)
        assert float(kl_knn(p, randn(3000, 2, seed=2), k=5)) == pytest.approx(
            0, abs=0.05
        )

    def test_duplicates_give_non_finite_values(self):
        # the paper's Fig. 13 instability: not clipped, not hidden
        p = torch.tensor([[0.0], [0.0], [1.0]])
        q = torch.tensor([[2.0], [3.0]])
        assert kl_knn(p, q, 1) == math.inf
        q_with_p = torch.tensor([[1.0], [3.0]])
        assert kl_knn(torch.tensor([[0.0], [0.5], [1.0]]), q_with_p, 1) == -math.inf

    def test_too_few_samples(self):
        with pytest.raises(ValueError, match="k \\+ 1 = 3 samples of P"):
            kl_knn(randn(2, 1, seed=0), randn(5, 1, seed=1), 2)


class TestConditionalKl:
    def test_is_the_joint_minus_the_marginal_divergence(self):
        x, y = randn(14, 3, seed=4), randn(14, 2, seed=5)
        xf, yf, xc, yc = x[:7], y[:7], x[7:], y[7:]
        joint = kl_reference(
            np.concatenate([xc, yc], 1), np.concatenate([xf, yf], 1), 2
        )
        marginal = kl_reference(xc.numpy(), xf.numpy(), 2)
        got = conditional_kl(xf, yf, xc, yc, k=2)
        assert abs(joint - marginal) > 1e-3
        assert float(got) == pytest.approx(joint - marginal, rel=1e-10)

    def test_a_shifted_conditional(self):
        # x ~ N(0, 1) in both halves; y | x ~ N(x, 1) then N(x + 1, 1): D = 0.5
        x = randn(2, 3000, 1, seed=7)
        noise = randn(2, 3000, 1, seed=8)
        yf, yc = x[0] + noise[0], x[1] + noise[1] + 1.0
        got = float(conditional_kl(x[0], yf, x[1], yc, k=5))
        assert got == pytest.approx(0.5, abs=0.12)
        same = float(conditional_kl(x[0], yf, x[1], x[1] + noise[1], k=5))
        assert same == pytest.approx(0.0, abs=0.1)


class TestCmmd:
    @settings(max_examples=25, deadline=None)
    @given(
        n_f=st.integers(1, 8),
        n_c=st.integers(1, 8),
        sigma=st.floats(0.3, 3.0),
        sigma_y=st.floats(0.3, 3.0),
        lam=st.floats(1e-3, 1.0),
        seed=st.integers(0, 2**16),
    )
    def test_equals_ren_et_al(self, n_f, n_c, sigma, sigma_y, lam, seed):
        x, y = randn(n_f + n_c, 3, seed=seed), randn(n_f + n_c, 2, seed=seed + 1)
        xf, yf, xc, yc = x[:n_f], y[:n_f], x[n_f:], y[n_f:]
        expected = cmmd_reference(
            *(v.numpy() for v in (xf, yf, xc, yc)), sigma, sigma_y, lam
        )
        got = cmmd(xf, yf, xc, yc, sigma, sigma_y=sigma_y, lam=lam)
        assert float(got) >= -1e-9  # a squared norm
        assert float(got) == pytest.approx(expected, rel=1e-8, abs=1e-10)

    def test_identical_halves_and_symmetry(self):
        x, y = randn(10, 3, seed=1), randn(10, 2, seed=2)
        assert abs(float(cmmd(x, y, x, y, 1.3, lam=0.05))) < 1e-12
        ab = cmmd(x[:4], y[:4], x[4:], y[4:], 1.3, lam=0.05)
        ba = cmmd(x[4:], y[4:], x[:4], y[:4], 1.3, lam=0.05)
        assert float(ab) > 1e-3
        torch.testing.assert_close(ab, ba, rtol=1e-10, atol=0)

    def test_batch_dims(self):
        x, y = randn(3, 8, 2, seed=3), randn(3, 8, 1, seed=4)
        got = cmmd(x[:, :4], y[:, :4], x[:, 4:], y[:, 4:], 0.7, lam=0.2)
        for b in range(3):
            expected = cmmd_reference(
                x[b, :4].numpy(),
                y[b, :4].numpy(),
                x[b, 4:].numpy(),
                y[b, 4:].numpy(),
                0.7,
                0.7,
                0.2,
            )
            assert float(got[b]) == pytest.approx(expected, rel=1e-8)

    @pytest.mark.parametrize("lam", [0.0, -1.0, float("nan"), float("inf")])
    def test_bad_lam(self, lam):
        x, y = randn(4, 2, seed=0), randn(4, 1, seed=1)
        with pytest.raises(ValueError, match="lam must be finite and > 0"):
            cmmd(x[:2], y[:2], x[2:], y[2:], lam=lam)


class TestEntropyRewards:
    def test_re3_and_rise(self):
        d = torch.tensor([0.0, 0.5, 3.0], dtype=torch.float64)
        np.testing.assert_allclose(re3_reward(d).numpy(), np.log(1 + d.numpy()))
        np.testing.assert_allclose(rise_reward(d, 0.5).numpy(), np.sqrt(d.numpy()))
        np.testing.assert_allclose(rise_reward(d, 0.25).numpy(), d.numpy() ** 0.75)

    @pytest.mark.parametrize("alpha", [1.0, 0.0, -0.5, float("nan")])
    def test_bad_alpha(self, alpha):
        with pytest.raises(ValueError, match="alpha must be finite"):
            rise_reward(torch.ones(2), alpha)
