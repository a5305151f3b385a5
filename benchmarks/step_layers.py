"""Where one collection step of the paper's PPO goes, layer by layer.

    python -m benchmarks.step_layers [--env hopper] [--steps 2000] [--rounds 3]
                                     [--out results/benchmarks]

The paper's PPO collects one env (``PPOConfig`` defaults). This times, in one
process and one thread, the microseconds per step of each layer of that
collection, each layer including the ones below it:

- ``mujoco``: the unwrapped gymnasium env's ``step`` (physics, reward,
  observation);
- ``gymnasium``: the env with gymnasium's wrappers (time limit, order and
  passive checks);
- ``vector``: gymnasium's ``SyncVectorEnv`` of that one env (what the run's
  ``ResumableVectorEnv`` wraps);
- ``torchrl_env``: TorchRL's ``GymEnv`` over it, ``step_and_maybe_reset``
  (actions read, observations, rewards and done flags written, the reset);
- ``+ <transform>``: the run's env with its transforms up to that one (the
  float conversion, the rounding, the intrinsic reward, the episode sums,
  the step counter);
- the policy's forward alone: the ``ProbabilisticActor`` and the
  :class:`~torchrl_maxconddiv.trainers.ppo.TensorActor` the fast path
  collects with.

Each figure is the best of ``--rounds`` runs of ``--steps`` steps (random
actions, resets included). What the layers above ``vector`` add is TorchRL's
plumbing and the package's transforms; ``docs/training.md`` (Throughput)
quotes the table. Writes ``<out>/step_layers_<env>.{json,md}``.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from benchmarks.run import machine, write_report
from torchrl_maxconddiv._compat import gym_env_of
from torchrl_maxconddiv.trainers import default_config
from torchrl_maxconddiv.trainers.ppo import TensorActor, make_ppo_modules
from torchrl_maxconddiv.trainers.train_env import make_train_env


def best_us(fn, steps: int, rounds: int) -> float:
    """Best over ``rounds`` of the mean microseconds of ``steps`` calls."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(steps):
            fn()
        best = min(best, (time.perf_counter() - start) / steps)
    return 1e6 * best


def _gym_stepper(env, action: np.ndarray, every: int):
    """``env.step(action)``, with a reset every ``every`` steps (episodes end
    at 1,000; the vector env must not step an ended env)."""
    env.reset(seed=0)
    count = [0]

    def step():
        count[0] += 1
        if count[0] % every == 0:
            env.reset()
        env.step(action)

    return step


def _torchrl_stepper(env, action: torch.Tensor):
    carried = [env.reset()]

    def step():
        td = carried[0]
        td.set("action", action)
        _, carried[0] = env.step_and_maybe_reset(td)

    return step


def measure(env_name: str, steps: int, rounds: int) -> dict:
    torch.set_num_threads(1)
    config = default_config(env_name, seed=0)
    env = make_train_env(config)
    vector = gym_env_of(env.base_env)
    action = env.action_spec.rand()
    single = vector.envs[0]
    rows = []

    def add(layer: str, us: float) -> None:
        below = rows[-1]["us_per_step"] if rows else 0.0
        rows.append({"layer": layer, "us_per_step": us, "added_us": us - below})

    one = action[0].numpy()
    add("mujoco", best_us(_gym_stepper(single.unwrapped, one, 900), steps, rounds))
    add("gymnasium", best_us(_gym_stepper(single, one, 900), steps, rounds))
    add("vector", best_us(_gym_stepper(vector, action.numpy(), 900), steps, rounds))
    add("torchrl_env", best_us(_torchrl_stepper(env.base_env, action), steps, rounds))
    for k in range(1, len(env.transform) + 1):
        layers = [copy.deepcopy(t) for t in env.transform[:k]]
        partial = TransformedEnv(env.base_env, Compose(*layers))
        us = best_us(_torchrl_stepper(partial, action), steps, rounds)
        add(f"+ {type(env.transform[k - 1]).__name__}", us)
    policy, _ = make_ppo_modules(config, env)
    fast = TensorActor(config, policy)
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actors = {
            "ProbabilisticActor": best_us(lambda: policy(td), steps, rounds),
            "TensorActor": best_us(lambda: fast(td), steps, rounds),
        }
    env.close()
    return {
        "command": f"python -m benchmarks.step_layers --env {env_name} "
        f"--steps {steps} --rounds {rounds}",
        "machine": machine(),
        "env": env_name,
        "num_envs": config.num_envs,
        "layers": rows,
        "policy_us": actors,
    }


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"# One collection step of the paper's PPO on {result['env']}, by layer",
        "",
        f"Command: `{result['command']}`. Machine: {m['cpu']}, {m['cores']} cores, "
        f"torch {m['torch']}; one thread, {result['num_envs']} env. "
        "Each row includes the rows above it; best of the rounds.",
        "",
        "| layer | us per step | added |",
        "| --- | ---: | ---: |",
    ]
    for row in result["layers"]:
        lines.append(
            f"| {row['layer']} | {row['us_per_step']:.0f} | {row['added_us']:+.0f} |"
        )
    lines += ["", "| policy forward (one observation) | us |", "| --- | ---: |"]
    for name, us in result["policy_us"].items():
        lines.append(f"| {name} | {us:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    result = measure(args.env, args.steps, args.rounds)
    write_report(args.out, f"step_layers_{args.env}", result, markdown)
    return result


if __name__ == "__main__":
    main()
