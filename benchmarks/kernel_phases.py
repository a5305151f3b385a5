"""Where the CPU kernel's time goes, per env-step (HalfCheetah, 2 tau = 400).

    python -m benchmarks.kernel_phases [--out results/benchmarks]

One thread, timed in alternation (``benchmarks.run.timeit_interleaved``):

- the distance sweep of 3 queries over a full window (``_sqdist``, four
  coordinates per pass) against the same sweep one coordinate per pass
  (written here: the kernel's sweep before it was blocked), and the one-query
  sweep of single-row refreshes (``_sqdist`` with ``nq = 1``);
- the kernel rows (sweep, log-kernels, six exp rows: ``_kernel_rows``);
- the whole step per env-step on HalfCheetah transitions (random actions,
  rounded as in the paper; sigma = 1), and on Gaussian noise of the same shape
  (whose rows never need a refresh): their difference is what the refreshes
  cost on HalfCheetah data.

Writes ``<out>/kernel_phases.json``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from numba import njit, uintp

from benchmarks.run import env_transitions, machine, timeit_interleaved, write_json
from torchrl_maxconddiv import _cpu_kernel as kernel
from torchrl_maxconddiv import incremental as inc

WIDTH, DS, DA = 400, 17, 6
DIM, X_DIM = 2 * DS + DA, DS + DA


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})
def sweep_per_coordinate(window, queries, lo, hi, x_dim, out):
    """The distance sweep one coordinate per pass (the kernel's former form)."""
    ulo, uhi = uintp(lo), uintp(hi)
    for r in range(6):
        for j in range(ulo, uhi):
            out[r, j] = 0.0
    for k in range(uintp(window.shape[0])):
        part = uintp(0) if k < x_dim else uintp(1)
        q0, q1, q2 = queries[0, k], queries[1, k], queries[2, k]
        for j in range(ulo, uhi):
            w = window[k, j]
            t0, t1, t2 = w - q0, w - q1, w - q2
            out[part, j] += t0 * t0
            out[uintp(2) + part, j] += t1 * t1
            out[uintp(4) + part, j] += t2 * t2


def stepping(data: torch.Tensor):
    """A closure stepping one env through ``data`` [T, 1, d] (windows full),
    and the mean rows refreshed per step over one pass."""
    state = inc.init_state(1, WIDTH, DIM)
    stepper = inc.KernelStepper(state)
    parts = [(z[:, :DS], z[:, DS:X_DIM], z[:, X_DIM:]) for z in data]
    for p in parts[:WIDTH]:
        stepper.step_transitions(*p, 1.0, 1.0)
    cursor = iter(parts[WIDTH:] * 1_000_000)
    refreshed = []
    for p in parts[WIDTH:]:
        stepper.step_transitions(*p, 1.0, 1.0)
        refreshed.append(int(stepper.refreshed[0]))

    def step():
        stepper.step_transitions(*next(cursor), 1.0, 1.0)

    return step, float(np.mean(refreshed))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cheetah = env_transitions("HalfCheetah", 1, WIDTH + 600).double()
    rng = np.random.default_rng(0)
    window = np.ascontiguousarray(cheetah[:WIDTH, 0].numpy().T)  # [d, W]
    queries = np.ascontiguousarray(cheetah[WIDTH : WIDTH + 3, 0].numpy())
    sq = np.empty((6, WIDTH))
    rows = [np.empty((3, WIDTH)) for _ in range(4)]
    bits = np.empty(WIDTH, dtype=np.int64)
    noise = torch.from_numpy(rng.normal(size=tuple(cheetah.shape)))
    step_cheetah, refreshed_cheetah = stepping(cheetah)
    step_noise, refreshed_noise = stepping(noise)
    t = timeit_interleaved(
        {
            "sweep_3_queries": lambda: kernel._sqdist(
                window, queries, 3, 0, WIDTH, X_DIM, sq
            ),
            "sweep_3_queries_per_coordinate": lambda: sweep_per_coordinate(
                window, queries, 0, WIDTH, X_DIM, sq
            ),
            "sweep_1_query": lambda: kernel._sqdist(
                window, queries, 1, 0, WIDTH, X_DIM, sq
            ),
            "kernel_rows": lambda: kernel._kernel_rows(
                window, queries, 0, WIDTH, X_DIM, 0.5, 0.5, sq, *rows, bits
            ),
            "step_halfcheetah": step_cheetah,
            "step_noise": step_noise,
        },
        4.0,
        blocks=20,
    )
    us = {f"{name}_us": 1e6 * value for name, value in t.items()}
    result = {
        "command": "python -m benchmarks.kernel_phases",
        "machine": machine(),
        "threads": 1,
        "2tau": WIDTH,
        "d": f"{X_DIM}+{DIM - X_DIM}",
        **us,
        "sweep_blocked_speedup": t["sweep_3_queries_per_coordinate"]
        / t["sweep_3_queries"],
        "refreshed_rows_per_step_halfcheetah": refreshed_cheetah,
        "refreshed_rows_per_step_noise": refreshed_noise,
        "refresh_share_of_halfcheetah_step": 1
        - t["step_noise"] / t["step_halfcheetah"],
    }
    print(write_json(args.out, "kernel_phases.json", result).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
