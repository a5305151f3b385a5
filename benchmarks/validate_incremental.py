"""Accuracy of the incremental path over long runs with resets.

    python -m benchmarks.validate_incremental [--out results/benchmarks]

For each setting, a random walk of N envs (episode ends with probability
``p_done`` per step, 50-sigma jumps with probability 0.01) is fed to the
incremental estimator step by step (with each backend: the CPU kernel, the
default on CPU, and the torch ops), and every reward is compared with the
batched exact estimator (itself tested against the per-step exact path).
Writes ``incremental_accuracy.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch

from benchmarks.run import machine, write_json
from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv.batched import trajectory_ccsd

SETTINGS = [
    # (envs, steps, width 2 tau, state dim, action dim, sigma, p_done)
    (4, 100_000, 16, 2, 1, 1.0, 0.002),
    (2, 20_000, 50, 11, 3, 1.0, 0.001),
    (1, 3_000, 400, 17, 6, 1.0, 0.0005),
]


def rollout(n_envs, steps, ds, da, sigma, p_done, seed=0):
    gen = torch.Generator().manual_seed(seed)
    noise = (
        0.5 * sigma * torch.randn(steps, n_envs, ds, generator=gen, dtype=torch.float64)
    )
    jumps = (torch.rand(steps, n_envs, 1, generator=gen) < 0.01) * 50.0 * sigma
    s = (noise + jumps).cumsum(0)
    s_prev = torch.cat([torch.zeros(1, n_envs, ds, dtype=torch.float64), s[:-1]])
    a = torch.randn(steps, n_envs, da, generator=gen, dtype=torch.float64)
    z = torch.cat([s_prev, a, s], -1).transpose(0, 1)  # [N, T, d]
    done = torch.rand(n_envs, steps, generator=gen) < p_done
    return z, done


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # small sequential kernels: threads only add hand-offs
    rows = []
    for (n_envs, steps, width, ds, da, sigma, p_done), backend in itertools.product(
        SETTINGS, ("cpu_kernel", "torch")
    ):
        z, done = rollout(n_envs, steps, ds, da, sigma, p_done)
        x_dim = ds + da
        start = time.perf_counter()
        state = inc.init_state(n_envs, width, z.shape[-1])
        got = torch.empty(n_envs, steps, dtype=torch.float64)
        for t in range(steps):
            state, got[:, t] = inc.step(
                state, z[:, t], x_dim, sigma, sigma, inplace=True, backend=backend
            )
            state = inc.end_episodes(state, done[:, t])
        seconds = time.perf_counter() - start
        expected, _ = trajectory_ccsd(
            z, done, x_dim, width // 2, sigma, max_windows=max(1, 2**22 // width**2)
        )
        err = (got - expected).abs()
        rel = err / expected.abs().clamp_min(1e-12)
        worst = int(rel.argmax())
        rows.append(
            {
                "backend": backend,
                "envs": n_envs,
                "steps": steps,
                "2tau": width,
                "d": f"{x_dim}+{ds}",
                "episodes_ended": int(done.sum()),
                "max_rel_err": float(rel.max()),
                "reward_at_max_rel_err": float(expected.flatten()[worst]),
                "max_abs_err": float(err.max()),
                "median_rel_err": float(rel.median()),
                "max_abs_reward": float(expected.abs().max()),
                "all_finite": bool(torch.isfinite(got).all()),
                "incremental_seconds": seconds,
            }
        )
        print(rows[-1], flush=True)
    info = machine()
    out = write_json(
        args.out, "incremental_accuracy.json", {"machine": info, "rows": rows}
    ).parent
    lines = [
        "# Incremental path: accuracy over long runs",
        "",
        "Command: `python -m benchmarks.validate_incremental`",
        "",
        "Machine: " + ", ".join(f"{k}={v}" for k, v in info.items()),
        "",
        "| " + " | ".join(rows[0]) + " |",
        "|" + "---|" * len(rows[0]),
    ]
    for row in rows:
        lines.append(
            "| "
            + " | ".join(
                f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values()
            )
            + " |"
        )
    (out / "incremental_accuracy.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
