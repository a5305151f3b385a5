"""When a second kernel thread pays: the incremental step with one thread
against two, per env-step, and the CPU each uses.

    python -m benchmarks.kernel_threads [--out results/benchmarks]

For each number of envs ``N`` and transition size ``d`` (2 tau = 400; random
walks, as ``benchmarks.refresh_rate`` makes them), the step runs with
``threads=1`` (the serial twin, which starts no numba threads) and with
``threads=2`` (the parallel kernel), timed in alternation
(``benchmarks.run.timeit_interleaved``). ``cpu_per_wall`` is process CPU time
over wall time over 200 steps (the serial step's measured before the
parallel kernel ever runs): above 1 the call keeps a second core busy. The
kernel's own choice (:data:`~torchrl_maxconddiv._cpu_kernel.WORK_PER_THREAD`)
is printed beside.

Writes ``<out>/kernel_threads.json``.
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.run import machine, timeit_interleaved, write_json
from torchrl_maxconddiv import _cpu_kernel as kernel
from torchrl_maxconddiv import incremental as inc

WIDTH = 400


def _stepper(n_envs: int, dim: int, threads: int, seed: int):
    """A full-window stepper forced to ``threads``, and its next-step function."""
    gen = torch.Generator().manual_seed(seed)
    state = inc.init_state(n_envs, WIDTH, dim)
    stepper = inc.KernelStepper(state)
    stepper._threads = lambda steps=1: threads  # forced, not chosen
    walk = torch.zeros(n_envs, dim, dtype=torch.float64)

    def step():
        walk.add_(0.05 * (2 * torch.rand(n_envs, dim, generator=gen) - 1))
        stepper(walk.round(decimals=2), dim // 2, 1.0, 1.0)

    for _ in range(WIDTH + 10):  # fill the window
        step()
    return step, stepper


def _chosen(n_envs: int, dim: int) -> int:
    """The threads the kernel picks for this shape when torch allows two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        return inc.KernelStepper(inc.init_state(n_envs, WIDTH, dim))._threads()
    finally:
        torch.set_num_threads(threads)


def cpu_per_wall(step, calls: int) -> float:
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(calls):
        step()
    return (time.process_time() - cpu) / (time.perf_counter() - wall)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--min-time", type=float, default=1.0)
    args = parser.parse_args(argv)
    shapes = [(n_envs, dim) for dim in (8, 40) for n_envs in (1, 4, 16, 64)]
    # CPU of the serial step first: once the parallel kernel has run, numba's
    # OpenMP threads spin after each call and would be counted against it.
    serial_cpu = {
        shape: cpu_per_wall(_stepper(*shape, 1, seed=0)[0], 200) for shape in shapes
    }
    rows = []
    for n_envs, dim in shapes:
        steps = {t: _stepper(n_envs, dim, t, seed=t) for t in (1, 2)}
        fns = {t: steps[t][0] for t in steps}
        secs = timeit_interleaved(fns, args.min_time)
        auto = _chosen(n_envs, dim)
        row = {
            "n_envs": n_envs,
            "d": dim,
            "work": n_envs * dim * WIDTH,
            "us_per_env_step_1_thread": 1e6 * secs[1] / n_envs,
            "us_per_env_step_2_threads": 1e6 * secs[2] / n_envs,
            "speedup_2_threads": secs[1] / secs[2],
            "cpu_per_wall_1_thread": serial_cpu[n_envs, dim],
            "cpu_per_wall_2_threads": cpu_per_wall(fns[2], 200),
            "kernel_chooses": auto,
        }
        rows.append(row)
        print(
            f"d={dim:3d} N={n_envs:3d}: 1 thread "
            f"{row['us_per_env_step_1_thread']:7.2f} us/env-step "
            f"(cpu {row['cpu_per_wall_1_thread']:.2f}), 2 threads "
            f"{row['us_per_env_step_2_threads']:7.2f} "
            f"(cpu {row['cpu_per_wall_2_threads']:.2f}): "
            f"x{row['speedup_2_threads']:.2f}; chooses {auto}",
            flush=True,
        )
    result = {
        "machine": machine(),
        "window": WIDTH,
        "work_per_thread": kernel.WORK_PER_THREAD,
        "rows": rows,
    }
    print(write_json(args.out, "kernel_threads.json", result))
    return result


if __name__ == "__main__":
    main()
