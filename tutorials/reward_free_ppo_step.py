"""Reward-free PPO with MaxCondDiv, from a GymEnv to a few updates.

What you will learn:

1. how to drop :class:`~torchrl_maxconddiv.MaxCondDivTransform` into a TorchRL
   pipeline so that ``("next", "reward")`` becomes the intrinsic reward while the
   env's reward is still logged (``("next", "extrinsic_reward")``);
2. that TorchRL's ``Collector``, ``GAE`` and ``ClipPPOLoss`` then train on it with
   no change;
3. how to check the env with ``check_env_specs``.

Run it: ``python tutorials/reward_free_ppo_step.py`` (a few seconds on a CPU).
"""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform


def main(frames_per_batch: int = 200, batches: int = 3) -> list[float]:
    torch.manual_seed(0)
    # 1. The env: rounding noise first, then the intrinsic reward, which replaces
    #    "reward" (reward-free training). Pendulum: 3-d state, 1-d action.
    env = TransformedEnv(
        GymEnv("Pendulum-v1"),
        Compose(
            RoundTransform(2),
            MaxCondDivTransform(tau=25, sigma=1.0, replace_reward=True),
        ),
    )
    env.set_seed(0)
    check_env_specs(env)

    # 2. A small Gaussian policy and a value network.
    obs_dim, act_dim = 3, 1
    actor_net = nn.Sequential(
        nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 2 * act_dim)
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(actor_net, NormalParamExtractor()),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        spec=env.action_spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -2.0, "high": 2.0},
        return_log_prob=True,
    )
    critic = ValueOperator(
        nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 1)),
        in_keys=["observation"],
    )

    # 3. TorchRL's collector, advantage and loss: they read "reward", which is now
    #    the intrinsic reward.
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=frames_per_batch * batches,
        auto_register_policy_transforms=False,  # this policy needs no extra transform
    )
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic, entropy_coeff=1e-2)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)

    mean_intrinsic = []
    for batch in collector:
        nxt = batch["next"]
        # the objective is the intrinsic reward; the env's reward is only logged
        assert torch.equal(nxt["reward"], nxt["intrinsic_reward"])
        mean_intrinsic.append(nxt["intrinsic_reward"].mean().item())
        print(
            f"intrinsic reward {mean_intrinsic[-1]:.4f}   "
            f"extrinsic (logged) {nxt['extrinsic_reward'].mean().item():.3f}"
        )
        with torch.no_grad():
            advantage(batch)
        for minibatch in batch.reshape(-1).split(64):
            losses = loss(minibatch)
            total = (
                losses["loss_objective"]
                + losses["loss_critic"]
                + losses["loss_entropy"]
            )
            optim.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
            optim.step()
    collector.shutdown()
    return mean_intrinsic


if __name__ == "__main__":
    main()

# What next: docs/transform.md explains the reward modes, the window semantics and
# how the transform behaves in ParallelEnv and multi-process collectors.
