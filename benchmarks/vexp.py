"""The CPU kernel's vectorised ``exp`` against its former form.

    python -m benchmarks.vexp [--out results/benchmarks]

``_cpu_kernel._vexp`` rounds ``x log2 e`` to the integer ``k`` by adding
``1.5 * 2^52`` and reads ``k`` from the low mantissa bits; its former form
(written here) took ``k = floor(x log2 e + 0.5)`` and converted it with
``np.int64(k)``, for which AVX2 has no vector instruction, so LLVM converted
lane by lane. Both are timed in alternation on one row of a window (2 tau =
400 logs, one thread), with their largest error against ``math.exp`` in
ulps on 200,000 values in ``[-700, 0]``.

Writes ``<out>/vexp.json``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from numba import njit, uintp

from benchmarks.run import machine, timeit_interleaved, write_json
from torchrl_maxconddiv import _cpu_kernel as kernel

WIDTH = 400


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def vexp_lane_convert(x, out, bits, lo, hi):
    """The kernel's ``_vexp`` before this change (``k`` through int64)."""
    scale = bits.view(np.float64)
    for i in range(uintp(lo), uintp(hi)):
        v = max(x[i], kernel.EXP_MIN)
        k = math.floor(v * kernel._LOG2E + 0.5)
        r = (v - k * kernel._LN2_HI) - k * kernel._LN2_LO
        p = kernel._TAYLOR[0]
        for c in kernel._TAYLOR[1:]:
            p = p * r + c
        bits[i] = (np.int64(k) + 1023) << 52
        out[i] = p
    for i in range(uintp(lo), uintp(hi)):
        out[i] = out[i] * scale[i] if x[i] > kernel.PLAIN_EXP_MIN else 0.0


@njit(cache=True)
def _repeat(fn, x, out, bits, reps):
    for _ in range(reps):
        fn(x, out, bits, 0, x.shape[0])


def max_ulp(fn, x: np.ndarray) -> float:
    out, bits = np.empty_like(x), np.empty(len(x), dtype=np.int64)
    fn(x, out, bits, 0, len(x))
    ref = np.array([math.exp(v) for v in x])
    keep = x > kernel.PLAIN_EXP_MIN
    return float(np.max(np.abs(out[keep] - ref[keep]) / np.spacing(ref[keep])))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    x = -50.0 * rng.random(WIDTH)
    out, bits = np.empty(WIDTH), np.empty(WIDTH, dtype=np.int64)
    reps = 1000
    fns = {"vexp": kernel._vexp, "lane_convert": vexp_lane_convert}
    t = timeit_interleaved(
        {name: (lambda f=f: _repeat(f, x, out, bits, reps)) for name, f in fns.items()},
        4.0,
        blocks=20,
    )
    wide = -700.0 * rng.random(200_000)
    result = {
        "command": "python -m benchmarks.vexp",
        "machine": machine(),
        "threads": 1,
        "values": WIDTH,
        **{f"{name}_us": 1e6 * t[name] / reps for name in fns},
        "speedup": t["lane_convert"] / t["vexp"],
        **{f"{name}_max_ulp": max_ulp(f, wide) for name, f in fns.items()},
    }
    print(write_json(args.out, "vexp.json", result).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
