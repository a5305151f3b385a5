"""A short demo: MaxCondDiv intrinsic rewards along a random MountainCar rollout.

Run ``python -m torchrl_maxconddiv.demo`` (or ``maxconddiv-demo``). It builds
the paper's MountainCar setting (sigma = 0.1, 2 tau = 400, states rounded to two
decimals; its actions are one-hot and stay as they are), rolls out a uniformly
random policy and prints the intrinsic reward as the window fills and slides.
"""

from __future__ import annotations

import argparse

import torch
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform


def make_env(tau: int = 200, sigma: float = 0.1) -> TransformedEnv:
    """MountainCar-v0 with rounding (observations only: its actions are one-hot)."""
    return TransformedEnv(
        GymEnv("MountainCar-v0"),
        Compose(
            RoundTransform(2, action_keys=[]),
            MaxCondDivTransform(tau=tau, sigma=sigma),
        ),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="rollout length")
    parser.add_argument(
        "--tau", type=int, default=200, help="half window (2 tau = 400)"
    )
    parser.add_argument("--sigma", type=float, default=0.1, help="kernel width")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error("--steps must be >= 1")

    torch.manual_seed(args.seed)
    env = make_env(args.tau, args.sigma)
    env.set_seed(args.seed)
    check_env_specs(env)
    data = env.rollout(args.steps, break_when_any_done=False)
    reward = data["next", "intrinsic_reward"].squeeze(-1)
    done = data["next", "done"].squeeze(-1)
    print(
        f"MountainCar-v0, random policy, {args.steps} steps, "
        f"sigma={args.sigma}, 2*tau={2 * args.tau}"
    )
    print(f"{'step':>6} {'intrinsic reward':>18}")
    stride = max(1, args.steps // 20)
    for t in range(0, args.steps, stride):
        print(f"{t:>6} {reward[t].item():>18.6f}")
    print(
        f"episodes ended: {int(done.sum())}; reward mean {reward.mean():.6f}, "
        f"max {reward.max():.6f}; all finite: {bool(torch.isfinite(reward).all())}"
    )


if __name__ == "__main__":
    main()
