"""How often the incremental step refreshes rows, and what looser tolerances buy.

    python -m benchmarks.refresh_rate [--out results/benchmarks]

For each ``rtol`` of :func:`torchrl_maxconddiv.incremental.step`: the rows
recomputed exactly per env-step on HalfCheetah transitions (random actions,
rounded; 4 envs, 2 tau = 400, after the windows fill), and the largest relative
error against the exact batched estimator over 4 envs x 20,000 random-walk
steps with resets and 50-sigma jumps (2 tau = 16). Writes
``refresh_rate.json``.
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.run import env_transitions, machine, write_json
from benchmarks.validate_incremental import rollout
from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv.batched import trajectory_ccsd

RTOLS = (1e-9, 1e-7, 1e-6, 1e-5)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    z, done = rollout(4, 20_000, 2, 1, 1.0, 0.002)
    expected, _ = trajectory_ccsd(z, done, 3, 8, 1.0, max_windows=4096)
    cheetah = env_transitions("HalfCheetah", 4, 900).double()  # [T, 4, 40]
    rows = []
    for rtol in RTOLS:
        state = inc.init_state(4, 16, 5)
        got = torch.empty(4, 20_000, dtype=torch.float64)
        for t in range(z.shape[1]):
            state, got[:, t] = inc.step(
                state, z[:, t], 3, 1.0, 1.0, inplace=True, rtol=rtol
            )
            state = inc.end_episodes(state, done[:, t], inplace=True)
        rel = (got - expected).abs() / expected.abs().clamp_min(1e-12)
        stepper = inc.KernelStepper(inc.init_state(4, 400, 40))
        refreshed = 0
        for t in range(cheetah.shape[0]):
            stepper(cheetah[t], 23, 1.0, 1.0, rtol=rtol)
            if t >= 400:
                refreshed += int(stepper.refreshed.sum())
        rows.append(
            {
                "rtol": rtol,
                "max_rel_err_random_walk_2tau16": float(rel.max()),
                "refreshed_rows_per_env_step_halfcheetah_2tau400": refreshed
                / (4 * (cheetah.shape[0] - 400)),
            }
        )
        print(rows[-1], flush=True)
    write_json(args.out, "refresh_rate.json", {"machine": machine(), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
