"""What the transform pays when its state is not in cache (as inside a collector).

    python -m benchmarks.cache_effect [--out results/benchmarks]

``MaxCondDivTransform._step`` on B = 8 HalfCheetah transitions (2 tau = 400),
timed in alternation with hot caches and after reading an 8 MB buffer (which
evicts the ~1.4 MB of window state of 8 envs from L1/L2, as the env stepping of
a collector does); the cost of that read alone is measured and subtracted.
Writes ``<out>/cache_effect.json``.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.run import (
    env_transitions,
    machine,
    step_tds,
    timeit_interleaved,
    write_json,
)
from torchrl_maxconddiv import MaxCondDivTransform


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    width, n_envs = 400, 8
    data = env_transitions("HalfCheetah", n_envs, width + 64)
    transform = MaxCondDivTransform(tau=width // 2, sigma=1.0)
    tds = [step_tds(data[t], 17, 6, "cpu") for t in range(data.shape[0])]
    for root, nxt in tds[:width]:
        transform._step(root, nxt)
    cursor = iter(tds[width:] * 1_000_000)
    junk = np.ones(2**20)  # 8 MB

    def hot():
        root, nxt = next(cursor)
        transform._step(root, nxt)

    def cold():
        junk.sum()
        hot()

    t = timeit_interleaved(
        {"hot": hot, "cold": cold, "evict": junk.sum}, 2.0, blocks=20
    )
    result = {
        "command": "python -m benchmarks.cache_effect",
        "machine": machine(),
        "envs": n_envs,
        "2tau": width,
        "d": "23+17",
        "transform_us_per_env_step_hot": 1e6 * t["hot"] / n_envs,
        "transform_us_per_env_step_cold": 1e6 * (t["cold"] - t["evict"]) / n_envs,
        "state_bytes": sum(b.numel() * b.element_size() for b in transform.buffers()),
    }
    print(result)
    write_json(args.out, "cache_effect.json", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
