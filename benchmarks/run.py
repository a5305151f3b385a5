"""Benchmarks of the MaxCondDiv reward: one command, one table.

    python -m benchmarks.run [--out results/benchmarks] [--quick] [--device cpu]

Writes ``<out>/benchmarks.md`` (machine description and every table) and one CSV
per table. All figures of a row are measured in one process, in alternating
rounds (:func:`timeit_interleaved`), and speed is reported as ratios against the
naive paper estimator measured alongside.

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
import itertools
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.transforms import RNDTransform, Transform

from benchmarks.paper_naive import paper_step
from torchrl_maxconddiv import MaxCondDivPostProc, MaxCondDivTransform, ccsd
from torchrl_maxconddiv import incremental as inc

# (state dim, action dim) of the paper's environments (Table 1)
ENV_DIMS = {
    "MountainCar": (2, 1),
    "Hopper": (11, 3),
    "HalfCheetah": (17, 6),
    "Ant": (29, 8),
    # not an env: HalfCheetah's dims on a random walk (:func:`walk_transitions`)
    "RandomWalk": (17, 6),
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


def timeit_interleaved(
    fns: dict, min_time: float, min_reps: int = 3, blocks: int = 10
) -> dict:
    """Seconds per call of each function, measured in alternation: ``blocks``
    rounds, each running every function for ``min_time / blocks`` (at least
    ``min_reps`` calls over all rounds); each gets its best round.

    This shared 2-core VM runs 1.5-2x slower for seconds at a time: a figure
    measured after another would carry such a swing into their ratio. In
    alternation every figure sees the same phases, and the best round of each
    is from the quietest.
    """
    for fn in fns.values():
        fn()  # warm-up (compilation, first-call allocations)
    best = dict.fromkeys(fns, float("inf"))
    per_block = max(1, -(-min_reps // blocks))
    for _ in range(blocks):
        for name, fn in fns.items():
            reps, start = 0, time.perf_counter()
            while reps < per_block or time.perf_counter() - start < min_time / blocks:
                fn()
                reps += 1
            best[name] = min(best[name], (time.perf_counter() - start) / reps)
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


def env_transitions(
    env: str, n_envs: int, steps: int, seed: int = 0, walk_scale: float = 0.05
) -> torch.Tensor:
    """Transitions (s, a, s') of the paper's env under uniform random actions.

    Gymnasium's default observations (the paper's Table 1 dims), rounded to two
    decimals as in the paper; ``[steps, B, 2 ds + da]`` float32, one episode per
    env (MountainCar's action is its index).
    """
    if env == "RandomWalk":
        return walk_transitions(n_envs, steps, seed, walk_scale)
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


def walk_transitions(
    n_envs: int, steps: int, seed: int = 0, scale: float = 0.05
) -> torch.Tensor:
    """Transitions of a random walk with HalfCheetah's dims: ``s' = s + scale
    * u``, ``u`` uniform in ``[-1, 1]^17``, the action ``a = u[:6]``; rounded
    to two decimals, as :func:`env_transitions`. With steps of the order of
    ``sigma`` (``scale >= 0.5`` at ``sigma = 1``) each state's kernel sums are
    dominated by its neighbours in time, so that most cross sums lose their
    dominant term at every step and the incremental step refreshes them.
    """
    ds, da = ENV_DIMS["RandomWalk"]
    gen = np.random.default_rng(seed)
    u = gen.uniform(-1.0, 1.0, size=(steps, n_envs, ds))
    s = np.concatenate([np.zeros((1, n_envs, ds)), np.cumsum(scale * u, 0)])
    z = np.concatenate([s[:-1], u[..., :da], s[1:]], -1).round(2)
    return torch.as_tensor(z, dtype=torch.float32)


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


def bench_step_costs(
    quick: bool,
    device: str,
    envs=tuple(ENV_DIMS),
    widths=WIDTHS,
    batches=None,
    walk_scale: float = 0.05,
) -> list[dict]:
    rows = []
    min_time = 0.1 if quick else 1.0  # per figure, over its interleaved rounds
    batches = batches or ((1, 16) if quick else BATCHES)
    # Timed steps replay the transitions after the first window, in a cycle:
    # 64 of an env's (a replayed window holds repeats, which a cheap step
    # replays many times), 8,000 of the random walk's (cheap to make; no
    # repeats within a window at the rates measured here).
    extra = {env: 8_000 if env == "RandomWalk" else 64 for env in envs}
    data = {
        env: env_transitions(
            env, max(batches), max(widths) + extra[env], walk_scale=walk_scale
        )
        for env in envs
    }
    for env in envs:
        ds, da = ENV_DIMS[env]
        for width in widths:
            for b in batches:
                z = data[env][: width + extra[env], :b].to(device)
                x_dim = ds + da
                w = z[-width:].transpose(0, 1)  # [B, W, d], the last full window
                half = width // 2
                fns = {}

                wx = w[..., :x_dim].double().cpu().numpy()
                wy = w[..., x_dim:].double().cpu().numpy()
                fns["naive"] = lambda wx=wx, wy=wy: paper_step(wx, wy, 1.0)

                def exact(w=w, x_dim=x_dim, half=half):
                    return ccsd(
                        w[:, :half, :x_dim],
                        w[:, :half, x_dim:],
                        w[:, half:, :x_dim],
                        w[:, half:, x_dim:],
                    )

                fns["exact"] = exact

                for backend in ("torch", "cpu_kernel"):
                    if backend == "cpu_kernel" and device != "cpu":
                        continue
                    state = inc.init_state(b, width, 2 * ds + da, device=device)
                    zd = z.double()
                    for t in range(width):
                        state, _ = inc.step(state, zd[t], x_dim, 1.0, 1.0, inplace=True)
                    steps = itertools.cycle(list(zd[width:]))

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

                    fns[f"step_{backend}"] = inc_step

                # each step writes its reward into its own next TensorDict (no
                # clone in the timed call: the env gives a fresh one each step)
                tds = [step_tds(z[t], ds, da, device) for t in range(z.shape[0])]
                variants = {"transform": False}
                if env == "HalfCheetah" and width == 400 and b in (1, 16):
                    variants["compiled"] = True  # each costs a compilation
                for name, compile_ in variants.items():
                    transform = MaxCondDivTransform(
                        tau=half, sigma=1.0, compile=compile_
                    ).to(device)
                    for root, nxt in tds[:width]:
                        transform._step(root, nxt)
                    cursor = itertools.cycle(tds[width:])

                    def transform_step(transform=transform, cursor=cursor):
                        root, nxt = next(cursor)
                        transform._step(root, nxt)

                    fns[name] = transform_step

                rnd = RNDTransform(
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                    nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                ).to(device)
                root, nxt = tds[-1]
                fns["rnd"] = lambda rnd=rnd, root=root, nxt=nxt: rnd._step(root, nxt)

                t = timeit_interleaved(fns, min_time, min_reps=2)

                def per_env(name, t=t, b=b):
                    return 1e3 * t[name] / b if name in t else None

                def ratio(name, t=t):
                    return t["naive"] / t[name] if name in t else None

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
                        "naive_ms": per_env("naive"),
                        "exact_ms": per_env("exact"),
                        "step_torch_ms": per_env("step_torch"),
                        "step_kernel_ms": per_env("step_cpu_kernel"),
                        "transform_ms": per_env("transform"),
                        "compiled_ms": per_env("compiled"),
                        "rnd_ms": per_env("rnd"),
                        "naive/transform": ratio("transform"),
                        "naive/step_kernel": ratio("step_cpu_kernel"),
                        "naive/exact": ratio("exact"),
                        "naive/compiled": ratio("compiled"),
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


class _NoOp(Transform):
    """A transform that changes nothing: what a TransformedEnv costs by itself."""

    def _step(self, tensordict, next_tensordict):
        return next_tensordict


class _Timed:
    """Wraps a callable, summing the seconds spent in it."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args):
        start = time.perf_counter()
        try:
            return self.fn(*args)
        finally:
            self.seconds += time.perf_counter() - start


def bench_collector(quick: bool, rounds: int = 100) -> list[dict]:
    """frames/s of a Collector on 8 HalfCheetah envs (SerialEnv), random actions.

    The collectors live side by side and take turns: each round runs every one
    for a batch (800 frames), after a warm-up that fills the 2 tau = 400
    windows. A setting's overhead is the median over rounds of its frames/s
    against the no-reward collector's in the same round (this VM's slow phases
    last seconds: only neighbouring segments see the same machine); "best vs
    best" compares the settings' fastest batches. A no-op ``Transform`` in a
    ``TransformedEnv`` shows what TorchRL's transform plumbing costs by itself;
    ``in_reward_us_per_frame`` is the time spent inside the reward's own code
    (the transform's ``_step``, or the post-processor) per frame, timed around
    it during the rounds, and ``in_reward_share`` that time over the
    no-reward collector's median time per frame.
    """
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv, TransformedEnv

    n_envs, fpb = 8, 800  # 100 steps per env and batch
    rounds, segment, warmup = (2, 1, 1) if quick else (rounds, 1, 5)
    ds = 18
    timers = {}

    def make(kind: str):
        env = SerialEnv(n_envs, _make_halfcheetah)
        postproc = None
        transform = None
        if kind == "no-op transform (env)":
            env = TransformedEnv(env, _NoOp())
        elif kind == "maxconddiv (env transform)":
            transform = MaxCondDivTransform(tau=200, sigma=1.0)
        elif kind == "maxconddiv (collector postproc)":
            postproc = timers[kind] = _Timed(MaxCondDivPostProc(tau=200, sigma=1.0))
        elif kind == "rnd (env transform)":
            transform = RNDTransform(
                nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
                nn.Sequential(nn.Linear(ds, 64), nn.ReLU(), nn.Linear(64, 64)),
            )
        if transform is not None:
            env = TransformedEnv(env, transform)
            transform._step = timers[kind] = _Timed(transform._step)
        env.set_seed(0)
        return Collector(
            env, None, frames_per_batch=fpb, total_frames=-1, postproc=postproc
        )

    kinds = [
        "none",
        "no-op transform (env)",
        "maxconddiv (env transform)",
        "maxconddiv (collector postproc)",
        "rnd (env transform)",
    ]
    collectors = {kind: make(kind) for kind in kinds}
    iters = {kind: iter(c) for kind, c in collectors.items()}
    for it in iters.values():
        for _ in range(warmup):
            next(it)
    for timer in timers.values():
        timer.seconds = 0.0
    fps = {kind: [] for kind in kinds}
    for _ in range(rounds):
        for kind, it in iters.items():
            start, frames = time.perf_counter(), 0
            for _ in range(segment):
                frames += next(it).numel()
            fps[kind].append(frames / (time.perf_counter() - start))
    for c in collectors.values():
        c.shutdown()
    base = np.array(fps["none"])
    frame_us = 1e6 / float(np.median(base))
    rows = []
    for k, v in fps.items():
        v = np.array(v)
        in_reward = (
            1e6 * timers[k].seconds / (rounds * segment * fpb) if k in timers else 0.0
        )
        rows.append(
            {
                "setting": k,
                "frames_per_s_best": float(v.max()),
                "frames_per_s_median": float(np.median(v)),
                "overhead_vs_none": float(np.median(1 - v / base)),
                "overhead_min": float(np.min(1 - v / base)),
                "overhead_max": float(np.max(1 - v / base)),
                "best_vs_best": float(1 - v.max() / base.max()),
                "in_reward_us_per_frame": in_reward,
                "in_reward_share": in_reward / frame_us,
                "rounds": rounds,
            }
        )
    for row in rows:
        print(_fmt_row(row), flush=True)
    return rows


def write_json(out: str | Path, name: str, result: dict) -> Path:
    """Writes ``result`` to ``<out>/<name>`` (indented JSON), creating ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    path.write_text(json.dumps(result, indent=2) + "\n")
    return path


def write_report(out: str | Path, name: str, result: dict, markdown) -> str:
    """Writes ``<out>/<name>.json`` and ``<out>/<name>.md`` (``markdown(result)``),
    prints the table and returns it: the common tail of a benchmark's ``main``."""
    write_json(out, f"{name}.json", result)
    text = markdown(result)
    (Path(out) / f"{name}.md").write_text(text)
    print(text)
    return text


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
    parser.add_argument(
        "--rounds", type=int, default=100, help="collector rounds (one batch each)"
    )
    parser.add_argument(
        "--envs", nargs="+", default=list(ENV_DIMS), choices=list(ENV_DIMS)
    )
    parser.add_argument("--widths", nargs="+", type=int, default=list(WIDTHS))
    parser.add_argument("--batches", nargs="+", type=int, default=None)
    parser.add_argument(
        "--walk-scale",
        type=float,
        default=0.05,
        help="RandomWalk's step size (walk_transitions)",
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(info, flush=True)
    steps = bench_step_costs(
        args.quick,
        args.device,
        tuple(args.envs),
        tuple(args.widths),
        args.batches,
        args.walk_scale,
    )
    write_csv(steps, out / f"step_cost_{args.device}.csv")
    sections = [
        "# Benchmarks",
        "",
        "Command: `python -m benchmarks.run"
        + "".join(f" {a}" for a in (sys.argv[1:] if argv is None else argv))
        + "`",
        "",
        "Machine: " + ", ".join(f"{k}={v}" for k, v in info.items()),
        "",
        f"## Per env-step cost ({args.device}, ms per env and step; full windows)",
        "",
        "Threads: torch's intra-op setting above; the CPU kernel (`step_kernel`, "
        "and the transform on CPU) splits B >= 2 envs into up to that many "
        "parallel chunks, one per `_cpu_kernel.WORK_PER_THREAD` window entries "
        "(`B * 2tau * d`), else runs in one thread. `naive` is NumPy (its BLAS "
        "may thread too).",
        "",
        md_table(steps),
    ]
    if not args.skip_collector:
        coll = bench_collector(args.quick, args.rounds)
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
