"""What each window split costs per env-step, on the kernel and exactly.

    python -m benchmarks.split_cost [--envs Hopper HalfCheetah] [--width 400]
                                    [--batch 4] [--steps 300] [--out DIR]

For random-action transitions of each env (:func:`benchmarks.run.env_transitions`,
the paper's dims), ``--batch`` envs, a window of ``--width`` = 2 tau, sigma = 1,
after the windows fill: the microseconds per env-step of the CPU kernel
(:class:`~torchrl_maxconddiv.incremental.KernelStepper`) with each split, and of
the exact estimator on every window
(:func:`~torchrl_maxconddiv.window.window_divergence` with
:func:`~torchrl_maxconddiv.ccsd`, what ``method="exact"`` computes) for the three
splits, timed in this process, one thread (the exact estimator over the first
``--exact-steps`` steps only: it is slow).
Writes ``split_cost.json`` and ``split_cost.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.run import ENV_DIMS, env_transitions, machine, write_report
from torchrl_maxconddiv import ccsd
from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv._cpu_kernel import set_threads
from torchrl_maxconddiv.window import SPLITS, window_divergence


def kernel_us(z: torch.Tensor, width: int, x_dim: int, split: str) -> float:
    """Microseconds per env-step of the kernel over ``z`` ``[T, N, d]`` after
    the first ``width`` steps (the fill)."""
    state = inc.init_state(z.shape[1], width, z.shape[-1])
    stepper = inc.KernelStepper(state, two_stacks=True, split=split)
    seconds = 0.0
    for t in range(z.shape[0]):
        start = time.perf_counter()
        stepper(z[t], x_dim, 1.0, 1.0)
        if t >= width:
            seconds += time.perf_counter() - start
    return 1e6 * seconds / ((z.shape[0] - width) * z.shape[1])


def exact_us(z: torch.Tensor, width: int, x_dim: int, split: str, steps: int) -> float:
    """Microseconds per env-step of the exact estimator on full windows."""
    z = z.double()
    lengths = torch.full((z.shape[1],), width)
    start = time.perf_counter()
    for t in range(width, width + steps):
        window = z[t - width + 1 : t + 1].transpose(0, 1)  # [N, W, d], oldest first
        window_divergence(
            window, lengths, x_dim, ccsd, split=split, sigma=1.0, sigma_y=1.0
        )
    return 1e6 * (time.perf_counter() - start) / (steps * z.shape[1])


def measure(envs, width: int, batch: int, steps: int, exact_steps: int) -> list[dict]:
    torch.set_num_threads(1)
    set_threads(1)
    rows = []
    for env in envs:
        ds, da = ENV_DIMS[env]
        z = env_transitions(env, batch, width + steps, seed=0)
        kernel_us(z[: width + 5], width, ds + da, "newest")  # compile
        row = {"env": env, "d": 2 * ds + da, "two_tau": width, "batch": batch}
        for split in SPLITS:
            row[f"kernel_{split}_us"] = min(
                kernel_us(z, width, ds + da, split) for _ in range(2)
            )
        for split in SPLITS:
            row[f"exact_{split}_us"] = exact_us(z, width, ds + da, split, exact_steps)
        rows.append(row)
        print(row, flush=True)
    return rows


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# What each window split costs per env-step",
        "",
        f"Command: `{result['command']}`. Machine: {m['cpu']}, {m['cores']} cores, "
        f"torch {m['torch']}; one thread, sigma = 1, random-action transitions, "
        "full windows. Microseconds per env-step; `kernel`: the O(tau d) CPU "
        "kernel, `exact`: the divergence recomputed on every window (O(tau^2 d)).",
        "",
        "| env | d | 2 tau | envs | kernel halves | kernel overlap | kernel newest "
        "| exact halves | exact overlap | exact newest | exact / kernel, halves "
        "| overlap | newest |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | ---: | ---: |",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['env']} | {r['d']} | {r['two_tau']} | {r['batch']} "
            + "".join(f"| {r[f'kernel_{s}_us']:.1f} " for s in SPLITS)
            + "".join(f"| {r[f'exact_{s}_us']:.0f} " for s in SPLITS)
            + "".join(
                f"| {r[f'exact_{s}_us'] / r[f'kernel_{s}_us']:.0f}x " for s in SPLITS
            )
            + "|"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["Hopper", "HalfCheetah"])
    parser.add_argument("--width", type=int, default=400)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--exact-steps", type=int, default=20)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    rows = measure(args.envs, args.width, args.batch, args.steps, args.exact_steps)
    result = {
        "command": "python -m benchmarks.split_cost "
        f"--envs {' '.join(args.envs)} --width {args.width} --batch {args.batch} "
        f"--steps {args.steps} --exact-steps {args.exact_steps}",
        "machine": machine(),
        "rows": rows,
    }
    write_report(args.out, "split_cost", result, markdown)
    return result


if __name__ == "__main__":
    main()
