"""The cost of every intrinsic reward in the same collector run.

    python -m benchmarks.rewards [--env halfcheetah] [--rounds 20] [--out DIR]

One :class:`~torchrl.collectors.Collector` per ``--method`` (and one with no
reward), each on the training env a run of that method builds
(:func:`~torchrl_maxconddiv.trainers.train_env.make_train_env`: 4 sub-envs,
rounding, the reward with ``replace_reward=True``), random actions, batches
of 400 frames. The collectors take turns, one batch each per round, after a
warm-up that fills the windows; a reward's env-side cost is the median over
rounds of its time per frame minus the no-reward collector's in the same
round (neighbouring batches see the same machine), and ``vs_rnd`` is that
cost over TorchRL's ``RNDTransform``'s (``--method rnd``). For the rewards
that learn (ICM, RND), ``update_us_per_frame`` is the time of the reward's
own gradient step on each batch (``IntrinsicReward.update``, what the
training loop adds per batch), per frame. MSEE and MaxRényi's table lookup is
timed with their starting table; their density rollouts (``density_steps``
per trained policy) are not in the collector.

Writes ``<out>/rewards_<env>.json`` and ``<out>/rewards_<env>.md``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import Transform

from benchmarks.run import machine, write_json
from torchrl_maxconddiv.trainers import METHODS, default_config
from torchrl_maxconddiv.trainers.rewards import make_reward
from torchrl_maxconddiv.trainers.train_env import (
    make_probe_env,
    make_train_env,
    random_policy,
)

FRAMES_PER_BATCH = 400


class _NoReward(Transform):
    """Writes the keys the training env's ``RewardSum`` reads, nothing else."""

    def _step(self, tensordict, next_tensordict):
        reward = next_tensordict.get("reward")
        next_tensordict.set("intrinsic_reward", torch.zeros_like(reward))
        next_tensordict.set("extrinsic_reward", reward)
        return next_tensordict

    def transform_reward_spec(self, reward_spec):
        spec = reward_spec["reward"]
        reward_spec["intrinsic_reward"] = spec.clone()
        reward_spec["extrinsic_reward"] = spec.clone()
        return reward_spec


def _collector(env_name: str, method: str, seed: int):
    config = default_config(env_name, method if method != "none" else "maxconddiv")
    config.seed = seed
    if method == "none":
        reward = None
        env = make_train_env(config, _NoReward())
    else:
        probe = make_probe_env(config)
        reward = make_reward(config, probe)
        probe.close()
        env = make_train_env(config, reward.transform)
    collector = Collector(
        env,
        random_policy(env),
        frames_per_batch=FRAMES_PER_BATCH,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    return collector, reward


def bench(env_name: str, methods: list[str], rounds: int, warmup: int) -> list[dict]:
    """Per-frame times of every method's collector, taking turns."""
    torch.set_num_threads(1)
    kinds = ["none", *methods]
    made = {kind: _collector(env_name, kind, seed=0) for kind in kinds}
    iters = {kind: iter(c) for kind, (c, _) in made.items()}
    for it in iters.values():
        for _ in range(warmup):
            next(it)
    per_frame = {kind: [] for kind in kinds}
    update = {kind: [] for kind in kinds}
    for _ in range(rounds):
        for kind, it in iters.items():
            start = time.perf_counter()
            batch = next(it)
            per_frame[kind].append((time.perf_counter() - start) / batch.numel())
            reward = made[kind][1]
            if reward is not None and reward.loss is not None:
                start = time.perf_counter()
                reward.update(batch)
                update[kind].append((time.perf_counter() - start) / batch.numel())
    for collector, _ in made.values():
        collector.shutdown()
    base = np.array(per_frame["none"])
    cost = {k: np.array(v) - base for k, v in per_frame.items()}
    rnd = float(np.median(cost["rnd"])) if "rnd" in cost else float("nan")
    rows = []
    for kind in kinds:
        median_cost = float(np.median(cost[kind]))
        rows.append(
            {
                "method": kind,
                "us_per_frame": 1e6 * float(np.median(per_frame[kind])),
                "reward_us_per_frame": 1e6 * median_cost,
                "reward_share": median_cost / float(np.median(base)),
                "vs_rnd": median_cost / rnd if kind != "none" else float("nan"),
                "update_us_per_frame": (
                    1e6 * float(np.median(update[kind])) if update[kind] else 0.0
                ),
                "rounds": rounds,
            }
        )
    return rows


def markdown(env_name: str, rows: list[dict], info: dict) -> str:
    lines = [
        f"# Every reward's cost in one collector run: {env_name}",
        "",
        f"`python -m benchmarks.rewards --env {env_name} --rounds "
        f"{rows[0]['rounds']}`; {info['cpu']}, torch threads 1. 4 sub-envs, "
        f"random actions, {FRAMES_PER_BATCH} frames per batch; medians over "
        "rounds of the collectors taking turns.",
        "",
        "| method | us / frame | reward's env-side us / frame | share of a "
        "no-reward frame | vs RND | reward's own update, us / frame |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        vs = "" if r["method"] == "none" else f"{r['vs_rnd']:.2f}"
        lines.append(
            f"| {r['method']} | {r['us_per_frame']:.1f} | "
            f"{r['reward_us_per_frame']:.1f} | {100 * r['reward_share']:.1f} % | "
            f"{vs} | {r['update_us_per_frame']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument(
        "--methods", nargs="+", default=[m for m in METHODS if m != "random"]
    )
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    rows = bench(args.env, args.methods, args.rounds, args.warmup)
    info = machine()
    for r in rows:
        print(
            f"{r['method']:>11}  {r['us_per_frame']:8.1f} us/frame  reward "
            f"{r['reward_us_per_frame']:8.1f} us  vs rnd {r['vs_rnd']:.2f}  "
            f"update {r['update_us_per_frame']:.1f} us",
            flush=True,
        )
    result = {"env": args.env, "machine": info, "rows": rows}
    path = write_json(args.out, f"rewards_{args.env}.json", result)
    (path.parent / f"rewards_{args.env}.md").write_text(markdown(args.env, rows, info))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
