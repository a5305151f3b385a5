"""How many tensor operations the torch backend of the incremental step issues.

    python -m benchmarks.op_count [--out results/benchmarks]

Counts the ATen calls of ``incremental.step(backend="torch")`` under
``torch.profiler`` (views and allocations listed apart) for full windows of
HalfCheetah's size, and writes ``op_count.json`` (why that backend is
overhead-bound on a CPU).
"""

from __future__ import annotations

import argparse

import torch
from torch.profiler import profile

from benchmarks.run import env_transitions, machine, write_json
from torchrl_maxconddiv import incremental as inc

VIEWS = {
    "aten::as_strided", "aten::view", "aten::unsqueeze", "aten::select",
    "aten::slice", "aten::expand", "aten::transpose", "aten::squeeze",
    "aten::unbind", "aten::alias", "aten::t", "aten::permute", "aten::empty",
    "aten::empty_strided", "aten::detach", "aten::_reshape_alias",
    "aten::reshape", "aten::_unsafe_view", "aten::narrow", "aten::lift_fresh",
}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    width, ds, da, steps = 400, 17, 6, 50
    z = env_transitions("HalfCheetah", 1, width + steps).double()
    state = inc.init_state(1, width, z.shape[-1])
    for t in range(width):
        state, _ = inc.step(state, z[t], ds + da, 1.0, 1.0, backend="torch")
    with profile() as prof:
        for t in range(width, width + steps):
            state, _ = inc.step(state, z[t], ds + da, 1.0, 1.0, backend="torch")
    events = prof.key_averages()
    total = sum(e.count for e in events) / steps
    kernels = sum(e.count for e in events if e.key not in VIEWS) / steps
    result = {
        "machine": machine(),
        "setting": "HalfCheetah transitions, 2tau=400, d=23+17, B=1, full windows",
        "backend": "torch (the CPU kernel is one call per step)",
        "aten_calls_per_step": total,
        "non_view_calls_per_step": kernels,
    }
    print(write_json(args.out, "op_count.json", result).read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
