"""How much the incremental step refreshes, by data, with and without the two
stacks.

    python -m benchmarks.walk_refresh [--out results/benchmarks/random-walk]
                                      [--envs 16] [--steps 1000]

For each step ``scale`` of :func:`benchmarks.run.walk_transitions`
(HalfCheetah's dims) and for random-action transitions of Hopper,
HalfCheetah and Ant (:func:`benchmarks.run.env_transitions`), ``--envs``
envs, 2 tau = 400, sigma = 1, ``rtol`` 1e-9, one thread, after the windows
fill, over ``--steps`` steps: the rows the kernel recomputes exactly per
env-step (``KernelStepper.refreshed``: a cross sum lost its dominant term),
the share of the state's sums kept on a log scale (far-apart data: kernel
values below ``exp(-600)``), and the microseconds per env-step of
``KernelStepper`` without and with ``two_stacks`` (the transform's setting),
timed in this process in alternation (best of ``--rounds``), with their
ratio. ``python -m benchmarks.run --envs RandomWalk --walk-scale S`` times
the transform against the paper's estimator on the same data. Writes
``walk_refresh.json`` and ``walk_refresh.md``.
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.run import env_transitions, machine, walk_transitions, write_report
from torchrl_maxconddiv import incremental as inc

SCALES = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
ENVS = ("Hopper", "HalfCheetah", "Ant")
X_DIMS = {"Hopper": 14, "HalfCheetah": 23, "Ant": 37, "RandomWalk": 23}
WIDTH = 400


def run(z: torch.Tensor, x_dim: int, two_stacks: bool) -> dict:
    """Steps ``z`` ``[T, N, d]`` (the first WIDTH steps fill the windows)."""
    steps, n_envs = z.shape[0] - WIDTH, z.shape[1]
    state = inc.init_state(n_envs, WIDTH, z.shape[-1])
    stepper = inc.KernelStepper(state, two_stacks=two_stacks)
    refreshed, log_share, seconds = 0, 0.0, 0.0
    for t in range(z.shape[0]):
        start = time.perf_counter()
        stepper(z[t], x_dim, 1.0, 1.0)
        if t >= WIDTH:
            seconds += time.perf_counter() - start
            refreshed += int(stepper.refreshed.sum())
            log_share += float((state.scale != 0).double().mean())
    return {
        "refreshed_rows_per_env_step": refreshed / (n_envs * steps),
        "log_scale_sum_share": log_share / steps,
        "us_per_env_step": 1e6 * seconds / (n_envs * steps),
    }


def measure(data: str, z: torch.Tensor, rounds: int) -> dict:
    best = {}
    for _ in range(rounds):
        for stacks in (False, True):
            got = run(z, X_DIMS[data.split(" ")[0]], stacks)
            old = best.get(stacks)
            if old is None or got["us_per_env_step"] < old["us_per_env_step"]:
                best[stacks] = got
    off, on = best[False], best[True]
    return {
        "data": data,
        "refreshed_rows_per_env_step": off["refreshed_rows_per_env_step"],
        "refreshed_rows_per_env_step_two_stacks": on["refreshed_rows_per_env_step"],
        "log_scale_sum_share": off["log_scale_sum_share"],
        "us_per_env_step": off["us_per_env_step"],
        "us_per_env_step_two_stacks": on["us_per_env_step"],
        "speedup": off["us_per_env_step"] / on["us_per_env_step"],
    }


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# The incremental step's refreshes, with and without the two stacks",
        "",
        f"Command: `{result['command']}`. Machine: {m['cpu']}, {m['cores']} "
        f"cores, torch {m['torch']}; one thread. {result['envs']} envs, "
        f"2 tau = {result['2tau']}, sigma = 1, {result['steps']} steps after "
        "the windows fill; times: best of "
        f"{result['rounds']} rounds in alternation, in one process.",
        "",
        "| data | refreshed rows / env-step | with two stacks | log-scale sums "
        "| us / env-step | with two stacks | speed-up |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row['data']} | {row['refreshed_rows_per_env_step']:.2f} | "
            f"{row['refreshed_rows_per_env_step_two_stacks']:.2f} | "
            f"{100 * row['log_scale_sum_share']:.1f} % | "
            f"{row['us_per_env_step']:.1f} | "
            f"{row['us_per_env_step_two_stacks']:.1f} | {row['speedup']:.2f}x |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks/random-walk")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=1_000)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    total = WIDTH + args.steps
    for scale in SCALES:
        z = walk_transitions(args.envs, total, seed=0, scale=scale).double()
        rows.append(measure(f"RandomWalk scale {scale}", z, args.rounds))
        print(rows[-1], flush=True)
    for env in ENVS:
        z = env_transitions(env, args.envs, total).double()
        rows.append(measure(env, z, args.rounds))
        print(rows[-1], flush=True)
    result = {
        "command": "python -m benchmarks.walk_refresh"
        + (f" --envs {args.envs}" if args.envs != 16 else "")
        + (f" --steps {args.steps}" if args.steps != 1_000 else ""),
        "machine": machine(),
        "2tau": WIDTH,
        "envs": args.envs,
        "steps": args.steps,
        "rounds": args.rounds,
        "rows": rows,
    }
    write_report(args.out, "walk_refresh", result, markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
