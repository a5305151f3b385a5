"""Benchmarks of the MaxCondDiv reward: one command, one table.

    python -m benchmarks.run [--out results/benchmarks] [--quick] [--device cpu]

Writes ``<out>/benchmarks.md`` (machine description and every table) and one CSV
per table. All figures of a table are measured side by side in one process, and
speed is reported as ratios against the naive paper estimator measured there.

Per env-step cost (ms), for B envs stepping together, full windows of 2 tau, on
transitions of the paper's envs under random actions (rounded to two decimals):

- ``naive``: a faithful re-implementation of the paper's estimator (Appendix E:
  float64, eight Gram matrices by expansion, one env at a time);
- ``exact``: :func:`torchrl_maxconddiv.ccsd` on all B windows in one call;
- ``step_torch`` / ``step_kernel``: :func:`torchrl_maxconddiv.incremental.step`
  alone (in place), with its torch backend and with its compiled CPU kernel
  (the default on CPU);
- ``transform``: :class:`MaxCondDivTransform` (incremental path, the kernel on
  CPU) stepping on TensorDicts, what an env pays per step;
- ``compiled``: the same transform with ``compile=True`` (HalfCheetah, 2 tau = 400,
  B = 1 and 16 only: each costs a compilation);
- ``rnd``: TorchRL's ``RNDTransform`` stepping on the same TensorDicts.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.transforms import RNDTransform

from benchmarks.paper_naive import paper_step
from torchrl_maxconddiv import MaxCondDivPostProc, MaxCondDivTransform, ccsd
from torchrl_maxconddiv import incremental as inc

# (state dim, action dim) of the paper's environments (Table 1)
ENV_DIMS = {
    "MountainCar": (2, 1),
    "Hopper": (11, 3),
    "HalfCheetah": (17, 6),
    "Ant": (29, 8),
}
BATCHES = (1, 16, 64)
WIDTHS = (50, 100, 400)


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }


def timeit(fn, min_time: float, min_reps: int = 3, blocks: int = 5) -> float:
    """Seconds per call: the best of ``blocks`` blocks of calls, each filling
    ``min_time / blocks`` (at least ``min_reps`` calls over all blocks).

    The best block, not the mean: this shared 2-core machine has bursts of
    other load that a mean would charge to whichever figure was running.
    """
    fn()
    best = float("inf")
    per_block = max(1, -(-min_reps // blocks))
    for _ in range(blocks):
        reps, start = 0, time.perf_counter()
        while reps < per_block or time.perf_counter() - start < min_time / blocks:
            fn()
            reps += 1
        best = min(best, (time.perf_counter() - start) / reps)
    return best


GYM_IDS = {
    "MountainCar": ("MountainCar-v0", {}),
    "Hopper": ("Hopper-v5", {"terminate_when_unhealthy": False}),
    "HalfCheetah": ("HalfCheetah-v5", {}),
    "Ant": (
        "Ant-v5",
        {
            "terminate_when_unhealthy": False,
            "exclude_current_positions_from_observation": False,
            "include_cfrc_ext_in_observation": False,
        },
    ),
}


def env_transitions(env: str, n_envs: int, steps: int, seed: int = 0) -> torch.Tensor:
    """Transitions (s, a, s') of the paper's env under uniform random actions.

    Gymnasium's default observations (the paper's Table 1 dims), rounded to two
    decimals as in the paper; ``[steps, B, 2 ds + da]`` float32, one episode per
    env (MountainCar's action is its index).
    """
    import gymnasium as gym

    env_id, kwargs = GYM_IDS[env]
    out = []
    for b in range(n_envs):
        e = gym.make(env_id, max_episode_steps=steps + 1, **kwargs)
        e.action_space.seed(seed + b)
        s, _ = e.reset(seed=seed + b)
        rows = []
        for _ in range(steps):
            a = e.action_space.sample()
            s2, *_ = e.step(a)
            rows.append(np.concatenate([s, np.atleast_1d(a), s2]).round(2))
            s = s2
        out.append(np.stack(rows))
        e.close()
    return torch.as_tensor(np.stack(out, 1), dtype=torch.float32)


def step_tds(z: torch.Tensor, ds: int, da: int, device: str):
    """(root, next) TensorDicts of one batched step from transitions [B, d]."""
    b = z.shape[0]
    root = TensorDict(
        observation=z[:, :ds], action=z[:, ds : ds + da], batch_size=[b], device=device
    )
    nxt = TensorDict(
        observation=z[:, ds + da :],
        done=torch.zeros(b, 1, dtype=torch.bool),
        reward=torch.zeros(b, 1),
        batch_size=[b],
        device=device,
    )
    return root, nxt


def bench_step_costs(quick: bool, device: str) -> list[dict]:
    rows = []
    min_time = 0.05 if quick else 0.3
    batches = (1, 16) if quick else BATCHES
    data = {
        env: env_transitions(env, max(batches), max(WIDTHS) + 64) for env in ENV_DIMS
    }
    for env, (ds, da) in ENV_DIMS.items():
        for width in WIDTHS:
            for b in batches:
                z = data[env][: width + 64, :b].to(device)
                x_dim = ds + da
                w = z[-width:].transpose(0, 1)  # [B, W, d], the last full window
                half = width // 2

                wx = w[..., :x_dim].double().cpu().numpy()
                wy = w[..., x_dim:].double().cpu().numpy()
                t_naive = timeit(
                    lambda wx=wx, wy=wy: paper_step(wx, wy, 1.0), min_time, 1
                )

                def exact(w=w, x_dim=x_dim, half=half):
                    return ccsd(
                        w[:, :half, :x_dim],
                        w[:, :half, x_dim:],
                        w[:, half:, :x_dim],
                        w[:, half:, x_dim:],
                    )

                t_exact = timeit(exact, min_time)

                step_costs = {}
                for backend in ("torch", "cpu_kernel"):
                    if backend == "cpu_kernel" and device != "cpu":
                        step_costs[backend] = None
                        continue
                    state = inc.init_state(b, width, 2 * ds + da, device=device)
                    zd = z.double()
                    for t in range(width):
                        state, _ = inc.step(state, zd[t], x_dim, 1.0, 1.0, inplace=True)
                    steps = iter(list(zd[width:]) * 10_000)

                    def inc_step(
                        state=state, steps=steps, backend=backend, x_dim=x_dim
                    ):
                        inc.step(
                            state,
                            next(steps),
                            x_dim,
                            1.0,
                            1.0,
                            inplace=True,
                            backend=backend,
                        )

                    step_costs[backend] = timeit(inc_step, min_time)

                # each step writes its reward into its own next TensorDict (no
                # clone in the timed call: the env gives a fresh one each step)
                transform = MaxCondDivTransform(tau=half, sigma=1.0).to(device)
                tds = [step_tds(z[t], ds, da, device) for t in range(z.shape[0])]
                for root, nxt in tds[:width]:
                    transform._step(root, nxt)
                cursor = iter(tds[width:] * 10_000)

                def transform_step(transform=transform, cursor=cursor):
                    root, nxt = next(cursor)
                    transform._step(root, nxt)

                t_transform = timeit(transform_step, min_time)

                t_compiled = None
                if env == "HalfCheetah" and width == 400 and b in (1, 16):
                    compiled = MaxCondDivTransform(tau=half, sigma=1.0, compile=True)
                    compiled = compiled.to(device)
                    for root, nxt in tds[:width]:
                        compiled._step(root, nxt)
                    cursor_c = iter(tds[width:] * 10_000)

                    def compiled_step(compiled=compiled, cursor=cursor_c):
                        root, nxt = next(cursor)
                        compiled._step(root, nxt)

                    t_compiled = timeit(compiled_step, min_time)

                rnd = RNDTransform(
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                ).to(device)
                root, nxt = tds[-1]

                def rnd_step(rnd=rnd, root=root, nxt=nxt):
                    rnd._step(root, nxt)

                t_rnd = timeit(rnd_step, min_time)

                state_bytes = sum(
                    t.numel() * t.element_size()
                    for t in inc.init_state(1, width, 2 * ds + da)
                )
                rows.append(
                    {
                        "env": env,
                        "d": f"{x_dim}+{ds}",
                        "2tau": width,
                        "B": b,
                        "naive_ms": 1e3 * t_naive / b,
                        "exact_ms": 1e3 * t_exact / b,
                        "step_torch_ms": 1e3 * step_costs["torch"] / b,
                        "step_kernel_ms": None
                        if step_costs["cpu_kernel"] is None
                        else 1e3 * step_costs["cpu_kernel"] / b,
                        "transform_ms": 1e3 * t_transform / b,
                        "compiled_ms": None
                        if t_compiled is None
                        else 1e3 * t_compiled / b,
                        "rnd_ms": 1e3 * t_rnd / b,
                        "naive/transform": t_naive / t_transform,
                        "naive/exact": t_naive / t_exact,
                        "naive/compiled": None
                        if t_compiled is None
                        else t_naive / t_compiled,
                        "state_bytes_per_env": state_bytes,
                        "gram_bytes_per_env": 8 * width * width,
                    }
                )
                print(_fmt_row(rows[-1]), flush=True)
    return rows


def _fmt_row(row: dict) -> str:
    return " ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
    )


def _make_halfcheetah():
    from torchrl.envs import GymEnv

    return GymEnv("HalfCheetah-v5", exclude_current_positions_from_observation=False)


def bench_collector(quick: bool) -> list[dict]:
    """frames/s of a Collector on 8 HalfCheetah envs (SerialEnv), random actions."""
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv, TransformedEnv

    n_envs, fpb = 8, 800
    total = fpb * (3 if quick else 12)
    ds = 18

    def make(kind: str):
        env = SerialEnv(n_envs, _make_halfcheetah)
        postproc = None
        if kind == "maxconddiv (env transform)":
            env = TransformedEnv(env, MaxCondDivTransform(tau=200, sigma=1.0))
        elif kind == "maxconddiv (collector postproc)":
            postproc = MaxCondDivPostProc(tau=200, sigma=1.0)
        elif kind == "rnd (env transform)":
            env = TransformedEnv(
                env,
                RNDTransform(
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                ),
            )
        env.set_seed(0)
        return Collector(
            env, None, frames_per_batch=fpb, total_frames=total, postproc=postproc
        )

    kinds = [
        "none",
        "maxconddiv (env transform)",
        "maxconddiv (collector postproc)",
        "rnd (env transform)",
    ]
    best = dict.fromkeys(kinds, 0.0)
    for _ in range(1 if quick else 3):  # alternate, keep the best of each
        for kind in kinds:
            collector = make(kind)
            it = iter(collector)
            next(it)  # warm-up batch (fills the 2 tau = 400 windows halfway)
            start, frames = time.perf_counter(), 0
            for batch in it:
                frames += batch.numel()
            best[kind] = max(best[kind], frames / (time.perf_counter() - start))
            collector.shutdown()
    base = best["none"]
    rows = [
        {"setting": k, "frames_per_s": v, "overhead_vs_none": 1 - v / base}
        for k, v in best.items()
    ]
    for row in rows:
        print(_fmt_row(row), flush=True)
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def md_table(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        cells = [
            (f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}")
            if isinstance(v, float)
            else ("-" if v is None else str(v))
            for v in row.values()
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--quick", action="store_true", help="a short smoke run")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-collector", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(info, flush=True)
    steps = bench_step_costs(args.quick, args.device)
    write_csv(steps, out / f"step_cost_{args.device}.csv")
    sections = [
        "# Benchmarks",
        "",
        "Command: `python -m benchmarks.run"
        + (" --quick" if args.quick else "")
        + (f" --device {args.device}" if args.device != "cpu" else "")
        + "`",
        "",
        "Machine: " + ", ".join(f"{k}={v}" for k, v in info.items()),
        "",
        f"## Per env-step cost ({args.device}, ms per env and step; full windows)",
        "",
        "Threads: torch's intra-op setting above; the CPU kernel (`step_kernel`, "
        "and the transform on CPU) splits B >= 2 envs into as many parallel "
        "chunks. `naive` is NumPy (its BLAS may thread too).",
        "",
        md_table(steps),
    ]
    if not args.skip_collector:
        coll = bench_collector(args.quick)
        write_csv(coll, out / "collector.csv")
        sections += [
            "",
            "## Collector: 8 HalfCheetah-v5 envs (SerialEnv), random actions, "
            "2 tau = 400",
            "",
            md_table(coll),
        ]
    (out / f"benchmarks_{args.device}.md").write_text("\n".join(sections) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
