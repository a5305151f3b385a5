"""Each throughput lever against its own baseline, in one process.

    python -m benchmarks.levers [--out results/benchmarks] [--repeats 4]

- ``ppo_update``: one PPO update (``variant="tanh_normal"``, HalfCheetah, a
  1,000-frame batch of 4 envs, 10 epochs of minibatches of 64) on
  ``update_path="fast"`` against ``"reference"``, the two built from one seed
  and updating copies of one batch, alternately;
- ``env_<name>``: collection with the MaxCondDiv reward and random actions
  (4 envs, batches of 400, 4,000 frames) on ``env_backend="vector"`` against
  ``"serial"``, alternately.

The first round of each is a warm-up (numba's kernels load, allocations) and
is dropped; the ratio is best against best. Writes ``<out>/levers.json`` and
``<out>/levers.md``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import torch

from benchmarks.run import machine, write_json


def ppo_update(repeats: int) -> dict[str, list[float]]:
    from torchrl.collectors import Collector

    from torchrl_maxconddiv.trainers import PPOConfig
    from torchrl_maxconddiv.trainers.ppo import build_ppo
    from torchrl_maxconddiv.trainers.train_env import make_train_env

    algorithms = {}
    for path in ("reference", "fast"):
        torch.manual_seed(0)
        config = PPOConfig(
            env="halfcheetah",
            variant="tanh_normal",
            num_envs=4,
            traj_length=250,
            update_path=path,
        )
        env = make_train_env(config)
        algorithms[path] = build_ppo(config, env)
    collector = Collector(
        env,
        algorithms["fast"].policy,
        frames_per_batch=1000,
        total_frames=1000,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    seconds = {path: [] for path in algorithms}
    for _ in range(repeats + 1):
        for path, algorithm in algorithms.items():
            start = time.perf_counter()
            algorithm.update(batch.clone(), 1000)
            seconds[path].append(time.perf_counter() - start)
    return {path: s[1:] for path, s in seconds.items()}


def env_step(name: str, repeats: int) -> dict[str, list[float]]:
    from torchrl.collectors import Collector

    from torchrl_maxconddiv.trainers import default_config
    from torchrl_maxconddiv.trainers.train_env import make_train_env, random_policy

    envs = {}
    for backend in ("serial", "vector"):
        config = default_config(name, "maxconddiv", num_envs=4, env_backend=backend)
        envs[backend] = make_train_env(config)
    fps = {backend: [] for backend in envs}
    for r in range(repeats + 1):
        for backend, env in envs.items():
            collector = Collector(
                env,
                random_policy(env),
                frames_per_batch=400,
                total_frames=4000 if r else 800,
            )
            start = time.perf_counter()
            frames = sum(b.numel() for b in collector)
            fps[backend].append(frames / (time.perf_counter() - start))
    return {backend: f[1:] for backend, f in fps.items()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--repeats", type=int, default=4)
    args = parser.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(1)
    update = ppo_update(args.repeats)
    rows = {
        "ppo_update": {
            "unit": "seconds per update",
            "baseline": "reference",
            "runs": update,
            "ratio": min(update["reference"]) / min(update["fast"]),
        }
    }
    for name in ("mountaincar", "halfcheetah"):
        fps = env_step(name, args.repeats)
        rows[f"env_{name}"] = {
            "unit": "frames/s",
            "baseline": "serial",
            "runs": fps,
            "ratio": max(fps["vector"]) / max(fps["serial"]),
        }
    result = {"machine": machine(), "threads": 1, "levers": rows}
    print(write_json(args.out, "levers.json", result))
    lines = [
        "# Throughput levers, each against its baseline in one process",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; "
        f"torch {result['machine']['torch']}; one thread.",
        "Command: `python -m benchmarks.levers`. Best against best of "
        f"{args.repeats} alternating rounds (a warm-up round dropped).",
        "",
        "| lever | baseline | unit | baseline best | lever best | speed-up |",
        "| --- | --- | --- | ---: | ---: | ---: |",
    ]
    for name, row in rows.items():
        lever = "fast" if name == "ppo_update" else "vector"
        best = min if row["unit"].startswith("seconds") else max
        lines.append(
            f"| {name} | {row['baseline']} | {row['unit']} | "
            f"{best(row['runs'][row['baseline']]):.3g} | "
            f"{best(row['runs'][lever]):.3g} | {row['ratio']:.2f}x |"
        )
    (Path(args.out) / "levers.md").write_text("\n".join(lines) + "\n")
    return result


if __name__ == "__main__":
    main()
