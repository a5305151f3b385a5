"""Independent float64 references, written from the formulas (not from the package)."""

from __future__ import annotations

import math

import numpy as np


def gram(a: np.ndarray, b: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian Gram matrix, entry (j, i) = exp(-||a_j - b_i||^2 / (2 sigma^2))."""
    out = np.empty((a.shape[0], b.shape[0]))
    for j in range(a.shape[0]):
        for i in range(b.shape[0]):
            out[j, i] = math.exp(-np.sum((a[j] - b[i]) ** 2) / (2.0 * sigma**2))
    return out


def ccsd_reference(xf, yf, xc, yc, sigma, sigma_y=None):
    """log S_f + log S_c - log X_fc - log X_cf for [n, d] arrays, by plain sums."""
    sigma_y = sigma if sigma_y is None else sigma_y
    xf, yf, xc, yc = (np.asarray(v, dtype=np.float64) for v in (xf, yf, xc, yc))
    k_ff, k_cc = gram(xf, xf, sigma), gram(xc, xc, sigma)
    k_fc, k_cf = gram(xf, xc, sigma), gram(xc, xf, sigma)
    kl_ff = k_ff * gram(yf, yf, sigma_y)
    kl_cc = k_cc * gram(yc, yc, sigma_y)
    kl_fc = k_fc * gram(yf, yc, sigma_y)
    kl_cf = k_cf * gram(yc, yf, sigma_y)
    n_f, n_c = xf.shape[0], xc.shape[0]
    s_f = sum(kl_ff[j].sum() / k_ff[j].sum() ** 2 for j in range(n_f))
    s_c = sum(kl_cc[j].sum() / k_cc[j].sum() ** 2 for j in range(n_c))
    x_fc = sum(kl_fc[j].sum() / (k_ff[j].sum() * k_fc[j].sum()) for j in range(n_f))
    x_cf = sum(kl_cf[j].sum() / (k_cc[j].sum() * k_cf[j].sum()) for j in range(n_c))
    terms = np.array([s_f, s_c, x_fc, x_cf])
    assert np.all(np.isfinite(terms)) and np.all(terms > 0), "reference underflow"
    return math.log(s_f) + math.log(s_c) - math.log(x_fc) - math.log(x_cf)


def joint_csd_reference(xf, yf, xc, yc, sigma, sigma_y=None):
    """log sum G_ff + log sum G_cc - 2 log sum G_fc, G = K * L, by plain sums."""
    sigma_y = sigma if sigma_y is None else sigma_y
    g_ff = gram(xf, xf, sigma) * gram(yf, yf, sigma_y)
    g_cc = gram(xc, xc, sigma) * gram(yc, yc, sigma_y)
    g_fc = gram(xf, xc, sigma) * gram(yf, yc, sigma_y)
    sums = np.array([g_ff.sum(), g_cc.sum(), g_fc.sum()])
    assert np.all(np.isfinite(sums)) and np.all(sums > 0), "reference underflow"
    return math.log(g_ff.sum()) + math.log(g_cc.sum()) - 2.0 * math.log(g_fc.sum())


def windowed(divergence, obs, action, next_obs, done, tau):
    """``divergence(xf, yf, xc, yc)`` of each step's window of ONE env's
    trajectory, by a plain loop.

    ``obs``, ``action``, ``next_obs``: ``[T, ...]`` arrays of the rollout's own
    triplets; ``done``: ``[T]``. The window holds the last <= 2 tau transitions
    of the episode, ``x = (s_t, a_t)``, ``y = s_{t+1}``; former = oldest n // 2,
    current = the rest; 0 while n < 2; emptied after a done step.
    """
    t_len = len(obs)
    obs, action, next_obs = (
        np.asarray(v, dtype=np.float64).reshape(t_len, -1)
        for v in (obs, action, next_obs)
    )
    window, rewards = [], []
    for t in range(t_len):
        window.append((np.concatenate([obs[t], action[t]]), next_obs[t]))
        window = window[-2 * tau :]
        n = len(window)
        if n < 2:
            rewards.append(0.0)
        else:
            x = np.stack([w[0] for w in window])
            y = np.stack([w[1] for w in window])
            h = n // 2
            rewards.append(divergence(x[:h], y[:h], x[h:], y[h:]))
        if bool(np.asarray(done[t]).any()):
            window = []
    return np.asarray(rewards)


def window_rewards(obs, action, next_obs, done, tau, sigma, sigma_y=None):
    """The MaxCondDiv reward of each step of ONE env's trajectory (:func:`windowed`
    with :func:`ccsd_reference`)."""

    def divergence(xf, yf, xc, yc):
        return ccsd_reference(xf, yf, xc, yc, sigma, sigma_y)

    return windowed(divergence, obs, action, next_obs, done, tau)


def window_joint_rewards(obs, action, next_obs, done, tau, sigma, sigma_y=None):
    """The MaxJDiv reward of each step of ONE env's trajectory (:func:`windowed`
    with :func:`joint_csd_reference`)."""

    def divergence(xf, yf, xc, yc):
        return joint_csd_reference(xf, yf, xc, yc, sigma, sigma_y)

    return windowed(divergence, obs, action, next_obs, done, tau)


def relaxed_distances(walls: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """Moves from ``source`` to every cell by Bellman-Ford relaxation until
    nothing changes (``inf``: a wall or unreachable): the plain formula
    ``d(c) = min(d(c), d(c') + 1)`` over the free neighbours ``c'``."""
    size = walls.shape[0]
    dist = np.full(walls.shape, np.inf)
    dist[source] = 0.0
    changed = True
    while changed:
        changed = False
        for row in range(size):
            for col in range(size):
                if walls[row, col]:
                    continue
                for d_row, d_col in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    r, c = row + d_row, col + d_col
                    if (
                        0 <= r < size
                        and 0 <= c < size
                        and dist[r, c] + 1 < dist[row, col]
                    ):
                        dist[row, col] = dist[r, c] + 1
                        changed = True
    return dist
