"""How much the incremental step refreshes on random walks, by step size.

    python -m benchmarks.walk_refresh [--out results/benchmarks/random-walk]

For each step ``scale`` of :func:`benchmarks.run.walk_transitions`
(HalfCheetah's dims, 4 envs, 2 tau = 400, sigma = 1, ``rtol`` 1e-9), after
the windows fill, over 1,000 steps: the rows the kernel recomputes exactly per
env-step (``KernelStepper.refreshed``: a cross sum lost its dominant term)
and the share of the state's sums kept on a log scale (far-apart data: kernel
values below ``exp(-600)``), the two costs that grow with the step size.
``python -m benchmarks.run --envs RandomWalk --walk-scale S`` times the step
against the paper's estimator on the same data. Writes ``walk_refresh.json``.
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.run import machine, walk_transitions, write_json
from torchrl_maxconddiv import incremental as inc

SCALES = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
WIDTH, N_ENVS, STEPS = 400, 4, 1_000


def measure(scale: float) -> dict:
    z = walk_transitions(N_ENVS, WIDTH + STEPS, seed=0, scale=scale).double()
    state = inc.init_state(N_ENVS, WIDTH, z.shape[-1])
    stepper = inc.KernelStepper(state)
    refreshed, log_share = 0, 0.0
    for t in range(z.shape[0]):
        stepper(z[t], 23, 1.0, 1.0)
        if t >= WIDTH:
            refreshed += int(stepper.refreshed.sum())
            log_share += float((state.scale != 0).double().mean())
    return {
        "scale": scale,
        "refreshed_rows_per_env_step": refreshed / (N_ENVS * STEPS),
        "log_scale_sum_share": log_share / STEPS,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks/random-walk")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for scale in SCALES:
        rows.append(measure(scale))
        print(rows[-1], flush=True)
    write_json(
        args.out,
        "walk_refresh.json",
        {
            "command": "python -m benchmarks.walk_refresh",
            "machine": machine(),
            "2tau": WIDTH,
            "envs": N_ENVS,
            "steps": STEPS,
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
