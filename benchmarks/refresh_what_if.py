"""What would keeping each cross sum's largest term apart save? A simulation.

    python -m benchmarks.refresh_what_if [--steps 1000] [--out results/benchmarks]

The kernel refreshes a row when the error bound of one of its *cross* sums
(``A^C``, ``B^C`` of a former row, ``A^F``, ``B^F`` of a current row) passes
``rtol`` times the sum: the sum lost a term that dominated it, and the rounding
and kernel errors of that term stay in the bound (``results/benchmarks/
refresh_rate.json``: 2.7 rows per env-step on HalfCheetah data, ~27 % of a
kernel step, ``kernel_phases.json``).

This script replays HalfCheetah transitions (random actions, rounded as in the
paper, sigma = 1, 2 tau = 400) through the cross sums in float64 numpy, with the
kernel's update and error-bound rules, under two bookkeepings:

- ``running``: one running sum per cross sum, as the kernel does now;
- ``top_rest``: the sum's largest present term held apart (value and slot;
  removed exactly, by dropping it, when it leaves the window; replaced, its
  value going to the rest, when a larger term arrives) plus a running sum of
  the rest with its own bound. A sum is stale when ``rest_err + eps_t * top``
  passes ``rtol * (top + rest)``.

A stale sum is recomputed exactly (as the kernel's refresh). Counts rows with a
stale cross sum per env-step, the figure ``refresh_rate`` reports for the
kernel. Writes ``<out>/refresh_what_if.json``. A simulation of a state layout
not built (two more numbers per sum, in both backends), not a measurement of
code the package runs.
"""

from __future__ import annotations

import argparse
import functools

import numpy as np

from benchmarks.run import env_transitions, machine, write_json

EPS = float(np.finfo(np.float64).eps)
RTOL = 1e-9
WIDTH, DS, DA = 400, 17, 6
X_DIM = DS + DA


class CrossSums:
    """The two cross sums (``K`` and ``K * L``) of every transition in the window,
    under one bookkeeping; arrays indexed by transition (time) index."""

    def __init__(self, n: int, top_rest: bool):
        self.top_rest = top_rest
        self.rest = np.zeros((2, n))
        self.err = np.zeros((2, n))
        self.top = np.zeros((2, n))
        self.top_at = np.full((2, n), -1)

    def exact(self, rows: np.ndarray, kernels: np.ndarray, members: np.ndarray):
        """Sums of ``rows`` recomputed from ``kernels`` ``[2, rows, members]``."""
        total = kernels.sum(-1)
        if self.top_rest:
            best = kernels.argmax(-1)
            self.top[:, rows] = np.take_along_axis(kernels, best[..., None], -1)[..., 0]
            self.top_at[:, rows] = members[best]
            self.rest[:, rows] = total - self.top[:, rows]
        else:
            self.rest[:, rows] = total
        self.err[:, rows] = 8 * EPS * self.rest[:, rows]

    def update(self, rows, sub_at, k_sub, add_at, k_add, eps_t) -> np.ndarray:
        """Every row loses term ``sub_at`` and gains ``add_at`` (kernels ``[2,
        rows]``); returns which rows have a stale sum."""
        rest, err = self.rest[:, rows], self.err[:, rows]
        if self.top_rest:
            top, top_at = self.top[:, rows], self.top_at[:, rows]
            leaving = top_at == sub_at
            top = np.where(leaving, 0.0, top)  # dropped: exact
            top_at = np.where(leaving, -1, top_at)
            k_sub = np.where(leaving, 0.0, k_sub)
        rest = rest - k_sub
        err = err + eps_t * k_sub + EPS * np.abs(rest)
        if self.top_rest:
            larger = k_add > top
            to_rest = np.where(larger, top, k_add)  # the former top or the new term
            top = np.where(larger, k_add, top)
            top_at = np.where(larger, add_at, top_at)
            k_add = to_rest
        rest = rest + k_add
        err = err + eps_t * k_add + EPS * rest
        self.rest[:, rows], self.err[:, rows] = rest, err
        bound, total = err, rest
        if self.top_rest:
            self.top[:, rows], self.top_at[:, rows] = top, top_at
            bound, total = err + eps_t * top, rest + top
        return (bound > RTOL * total).any(0)


def _kernels(z, x_dim, rows, cols) -> np.ndarray:
    """``[2, len(rows), len(cols)]``: K and K * L (sigma = sigma_y = 1)."""
    d = (z[rows, None, :] - z[None, cols, :]) ** 2
    log_k = -0.5 * d[..., :x_dim].sum(-1)
    return np.exp(np.stack([log_k, log_k - 0.5 * d[..., x_dim:].sum(-1)]))


def simulate(z: np.ndarray, x_dim: int = X_DIM, width: int = WIDTH) -> dict:
    """Rows refreshed per env-step under each bookkeeping, one env stepping
    through ``z`` ``[T, d]`` (centred; sigma = 1), from its first full window."""
    kernels = functools.partial(_kernels, z, x_dim)
    tau = width // 2
    n = len(z)
    steps = n - width
    books = {"running": CrossSums(n, False), "top_rest": CrossSums(n, True)}
    former, current = np.arange(tau), np.arange(tau, width)
    for book in books.values():
        book.exact(former, kernels(former, current), current)
        book.exact(current, kernels(current, former), former)
    stale_rows = dict.fromkeys(books, 0)
    for p in range(width, n):
        o, m = p - width, p - tau
        window = np.arange(o + 1, p + 1)
        former, current = window[: tau - 1], window[tau:]  # (m is recomputed)
        sq = z[np.append(window, o)] ** 2
        eps_t = 4 * EPS * (1 + sq[:, :x_dim].sum(1).max() + sq[:, x_dim:].sum(1).max())
        k_f = kernels(former, np.array([m, p]))  # F rows: C sums lose m, gain p
        k_c = kernels(current[:-1], np.array([o, m]))  # C rows: lose o, gain m
        for name, book in books.items():
            stale_f = book.update(former, m, k_f[..., 0], p, k_f[..., 1], eps_t)
            stale_c = book.update(current[:-1], o, k_c[..., 0], m, k_c[..., 1], eps_t)
            stale_rows[name] += int(stale_f.sum() + stale_c.sum())
            f_all, c_all = window[:tau], window[tau:]
            redo_f = np.append(former[stale_f], m)
            redo_c = np.append(current[:-1][stale_c], p)
            book.exact(redo_f, kernels(redo_f, c_all), c_all)
            book.exact(redo_c, kernels(redo_c, f_all), f_all)
    return {f"{k}_rows_per_step": v / steps for k, v in stale_rows.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    z = env_transitions("HalfCheetah", 1, WIDTH + args.steps).double().numpy()[:, 0]
    result = {
        "command": "python -m benchmarks.refresh_what_if",
        "machine": machine(),
        "2tau": WIDTH,
        "d": f"{X_DIM}+{DS}",
        "sigma": 1.0,
        "rtol": RTOL,
        "steps": args.steps,
        **simulate(z - z[0]),
    }
    r = result
    r["top_rest_saves"] = 1 - r["top_rest_rows_per_step"] / r["running_rows_per_step"]
    print(write_json(args.out, "refresh_what_if.json", result).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
