"""What a PPO loop's collection and update cost, layer by layer: the floors
under ``benchmarks.training``'s two PPO cases.

    python -m benchmarks.collection_floor [--case paper_hopper|tanh_halfcheetah]
        [--out results/benchmarks] [--rounds 3]

``paper_hopper`` is the paper PPO (one Hopper env, 1,000 steps per update),
``tanh_halfcheetah`` the first PPO (``variant="tanh_normal"``, 4
HalfCheetah envs, 250 steps each per update), both with Table 3's networks.
Each setting collects batches of the case's size with random actions unless
named, taking turns in rounds (this VM's slow phases last seconds):

- ``gymnasium``: the registered env's ``step`` in a Python loop (a
  ``SyncVectorEnv`` of the case's envs), random actions;
- ``Collector(GymEnv)``: TorchRL's ``Collector`` on a bare ``GymEnv`` of it
  (several envs: a ``GymWrapper`` of one gymnasium ``SyncVectorEnv``),
  ``RandomPolicy``;
- ``Collector(train env)``: the same on the run's training env
  (:func:`~torchrl_maxconddiv.trainers.train_env.make_train_env`: the vector
  env, float conversion, rounding, the MaxCondDiv reward, ``RewardSum``,
  ``StepCounter``), ``RandomPolicy``;
- ``Collector(train env, PPO policy)``: the PPO's collection policy
  (``update_path="fast"``'s ``TensorActor``);
- ``update floor``: what the update cannot go below: per minibatch, a
  forward, backward and fused-Adam step of two plain ``nn.Sequential`` MLPs
  of the config's sizes (``num_layers`` hidden layers of ``hidden``, tanh) on
  random rows, no loss beyond a mean square, as frames/s at the config's
  ``num_epochs * ceil(batch / minibatch_size) / batch`` minibatch steps per
  frame;
- ``PPO loop``: ``train`` of the case's config for 6,000 (Hopper) or 8,000
  frames, its ``frames_per_second`` (collection and updates; checkpoints
  off, the final evaluation 50 steps, as in ``benchmarks.training``).

The best round of each is kept; ``us_per_frame`` is its inverse. Writes
``<out>/collection_floor[_<case>].json`` and ``.md`` (no suffix for
``paper_hopper``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.run import machine, write_json

#: case -> (PPOConfig options, frames of the loop's run)
CASES = {
    "paper_hopper": (dict(env="hopper"), 6000),
    "tanh_halfcheetah": (
        dict(env="halfcheetah", variant="tanh_normal", num_envs=4, traj_length=250),
        8000,
    ),
}


def _collector_fps(collector, batches: int) -> float:
    start = time.perf_counter()
    frames = 0
    for _ in range(batches):
        frames += next(collector).numel()
    return frames / (time.perf_counter() - start)


def settings(case: str):
    """``{name: () -> frames/s}``: one measurement of each setting."""
    import gymnasium as gym
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, GymWrapper
    from torchrl.envs.utils import RandomPolicy

    from torchrl_maxconddiv.envs import env_facts
    from torchrl_maxconddiv.trainers import PPOConfig, train
    from torchrl_maxconddiv.trainers.ppo import build_ppo
    from torchrl_maxconddiv.trainers.train_env import make_train_env

    options, loop_frames = CASES[case]
    config = PPOConfig(
        **options,
        progress_every=0,
        checkpoint_every=10**9,
        eval_steps=50,
        checkpoint_eval_steps=0,
    )
    n_envs = config.num_envs
    batch = n_envs * config.traj_length
    env_id = env_facts(config.env).env_id
    raw = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync")
    raw.reset(seed=0)
    raw.action_space.seed(0)

    def gymnasium() -> float:
        start = time.perf_counter()
        for _ in range(config.traj_length):
            raw.step(raw.action_space.sample())  # the vector env resets itself
        return batch / (time.perf_counter() - start)

    def collector_of(env, policy):
        collector = Collector(
            env,
            policy,
            frames_per_batch=batch,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
        iterator = iter(collector)
        next(iterator)  # warm-up: numba's kernels load, the windows fill
        return iterator

    if n_envs > 1:  # one gymnasium SyncVectorEnv (TorchRL's num_envs is async)
        bare = GymWrapper(
            gym.vector.SyncVectorEnv(
                [lambda: gym.make(env_id)] * n_envs,
                autoreset_mode=gym.vector.AutoresetMode.DISABLED,
            )
        )
    else:
        bare = GymEnv(env_id)
    bare.set_seed(0)
    train_env = make_train_env(config)
    ppo_env = make_train_env(config)
    algorithm = build_ppo(config, ppo_env)
    iterators = {
        "Collector(GymEnv)": collector_of(bare, RandomPolicy(bare.action_spec)),
        "Collector(train env)": collector_of(
            train_env, RandomPolicy(train_env.action_spec)
        ),
        "Collector(train env, PPO policy)": collector_of(
            ppo_env, algorithm.collect_policy
        ),
    }

    def loop() -> float:
        with tempfile.TemporaryDirectory() as folder:
            metrics = train(dataclasses.replace(config, frames=loop_frames), folder)
        return metrics["frames_per_second"]

    def update_floor() -> float:
        obs_dim = train_env.observation_spec["observation"].shape[-1]
        act_dim = train_env.action_spec.shape[-1]
        act_dim *= 2 if config.variant == "tanh_normal" else 1  # loc and scale

        def mlp(outputs: int) -> torch.nn.Sequential:
            sizes = [obs_dim] + [config.hidden] * config.num_layers
            layers = []
            for a, b in zip(sizes[:-1], sizes[1:], strict=True):
                layers += [torch.nn.Linear(a, b), torch.nn.Tanh()]
            return torch.nn.Sequential(*layers, torch.nn.Linear(sizes[-1], outputs))

        actor, critic = mlp(act_dim), mlp(1)
        optimizers = [
            torch.optim.Adam(m.parameters(), lr=config.lr, fused=True)
            for m in (actor, critic)
        ]
        rows = torch.randn(config.minibatch_size, obs_dim)
        steps = 100
        start = time.perf_counter()
        for _ in range(steps):
            loss = actor(rows).square().mean() + critic(rows).square().mean()
            for optimizer in optimizers:
                optimizer.zero_grad()
            loss.backward()
            for optimizer in optimizers:
                optimizer.step()
        per_step = (time.perf_counter() - start) / steps
        per_epoch = -(-batch // config.minibatch_size)
        steps_per_frame = config.num_epochs * per_epoch / batch
        return 1.0 / (per_step * steps_per_frame)

    out = {"gymnasium": gymnasium}
    for name, iterator in iterators.items():
        out[name] = lambda it=iterator: _collector_fps(it, 1)
    out["update floor"] = update_floor
    out["PPO loop"] = loop
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--case", choices=tuple(CASES), default="paper_hopper")
    args = parser.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(1)
    measures = settings(args.case)
    fps = {name: [] for name in measures}
    for _ in range(args.rounds):
        for name, measure in measures.items():
            fps[name].append(measure())
    base = max(fps["gymnasium"])
    rows = [
        {
            "setting": name,
            "frames_per_s_best": max(values),
            "us_per_frame": 1e6 / max(values),
            "vs_gymnasium": max(values) / base,
            "rounds": values,
        }
        for name, values in fps.items()
    ]
    options, _ = CASES[args.case]
    result = {"machine": machine(), "case": args.case, "config": options, "rows": rows}
    stem = "collection_floor" + ("" if args.case == "paper_hopper" else f"_{args.case}")
    path = write_json(args.out, f"{stem}.json", result)
    lines = [
        f"# {args.case}: a PPO loop's collection and update, layer by layer",
        "",
        f"Config: `PPOConfig({options})`. Command: `python -m "
        f"benchmarks.collection_floor --case {args.case} --out {args.out}`; "
        f"{result['machine']['cpu']}, {result['machine']['cores']} cores, "
        "one torch thread. Best of "
        f"{args.rounds} rounds, the settings taking turns.",
        "",
        "| setting | frames/s | us per frame | frames/s vs gymnasium |",
        "| --- | ---: | ---: | ---: |",
    ]
    for row in rows:
        lines.append(
            f"| {row['setting']} | {row['frames_per_s_best']:.0f} | "
            f"{row['us_per_frame']:.0f} | {row['vs_gymnasium']:.2f} |"
        )
    (Path(args.out) / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
