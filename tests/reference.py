"""Independent float64 references, written from the formulas (not from the package)."""

from __future__ import annotations

import numpy as np


def gram(a: np.ndarray, b: np.ndarray, sigma: float) -> np.ndarray:
    """K[j, i] = exp(-|a_j - b_i|^2 / (2 sigma^2)), by plain loops."""
    out = np.empty((len(a), len(b)))
    for j in range(len(a)):
        for i in range(len(b)):
            out[j, i] = np.exp(-np.sum((a[j] - b[i]) ** 2) / (2 * sigma**2))
    return out


def ccsd_reference(xf, yf, xc, yc, sigma: float, sigma_y: float | None = None):
    """log S_f + log S_c - log X_fc - log X_cf, straight from the definition."""
    sigma_y = sigma if sigma_y is None else sigma_y
    xf, yf, xc, yc = (np.asarray(v, dtype=np.float64) for v in (xf, yf, xc, yc))
    k_ff, k_cc, k_fc = gram(xf, xf, sigma), gram(xc, xc, sigma), gram(xf, xc, sigma)
    l_ff, l_cc = gram(yf, yf, sigma_y), gram(yc, yc, sigma_y)
    l_fc = gram(yf, yc, sigma_y)
    s_f = sum((k_ff[j] * l_ff[j]).sum() / k_ff[j].sum() ** 2 for j in range(len(xf)))
    s_c = sum((k_cc[j] * l_cc[j]).sum() / k_cc[j].sum() ** 2 for j in range(len(xc)))
    x_fc = sum(
        (k_fc[j] * l_fc[j]).sum() / (k_ff[j].sum() * k_fc[j].sum())
        for j in range(len(xf))
    )
    x_cf = sum(
        (k_fc[:, j] * l_fc[:, j]).sum() / (k_cc[j].sum() * k_fc[:, j].sum())
        for j in range(len(xc))
    )
    return np.log(s_f) + np.log(s_c) - np.log(x_fc) - np.log(x_cf)


def window_rewards(obs, action, next_obs, done, tau, sigma, sigma_y=None):
    """The MaxCondDiv reward of each step of ONE env's trajectory, by a plain loop.

    ``obs``, ``action``, ``next_obs``: ``[T, ...]`` arrays of the rollout's own
    triplets; ``done``: ``[T]``. The window holds the last <= 2 tau transitions
    of the episode; former = oldest n // 2, current = the rest; 0 while n < 2;
    emptied after a done step.
    """
    t_len = len(obs)
    obs = np.asarray(obs, dtype=np.float64).reshape(t_len, -1)
    action = np.asarray(action, dtype=np.float64).reshape(t_len, -1)
    next_obs = np.asarray(next_obs, dtype=np.float64).reshape(t_len, -1)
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
            rewards.append(ccsd_reference(x[:h], y[:h], x[h:], y[h:], sigma, sigma_y))
        if bool(np.asarray(done[t]).any()):
            window = []
    return np.asarray(rewards)
