"""Hopper's online SAC: the package's build against a TorchRL-sota-style one.

    python -m benchmarks.sac_reference {package,sota} FRAMES > OUT.jsonl

Table 4's Hopper reference (``maxconddiv online --env hopper --algo sac
--terminate-when-unhealthy``) plateaus at 300-400 of task return. This
trains, in one process on one thread, either

- ``package``: the networks and ``SACLoss`` of
  :mod:`torchrl_maxconddiv.offline.online` (``_sac``) on the package's
  ``make_env("hopper", maxconddiv=False, terminate_when_unhealthy=True)``
  (root x observed, two-decimal rounding), or
- ``sota``: a build written here after TorchRL's
  ``sota-implementations/sac`` (plain ``GymEnv("Hopper-v5")`` with
  ``DoubleToFloat``, no rounding, no root x; ``NormalParamExtractor`` with
  ``scale_lb=0.1``; ``SACLoss(num_qvalue_nets=2, loss_function="l2",
  delay_qvalue=True, alpha_init=1.0)``),

with the same loop: one Adam (lr 3e-4) over the whole loss (TorchRL's
``group_optimizers`` of one lr is the same), ``SoftUpdate(eps=0.995)``,
5,000 random frames, then 1,000-frame batches each followed by 1,000 gradient
steps of 256. Prints one JSON line per batch: frames, the mean return of the
last five training episodes, the last step's losses, alpha and entropy, and
every 5,000 frames ``eval``, the mean return of 3 deterministic episodes on
an env seeded 10**6.
"""

from __future__ import annotations

import json
import sys
import time

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_maxconddiv.envs import make_env
from torchrl_maxconddiv.offline.online import OnlineConfig, _sac

RANDOM_FRAMES, BATCH_FRAMES, EVAL_EVERY = 5_000, 1_000, 5_000


def _package():
    def build(seed):
        return make_env(
            "hopper", seed=seed, maxconddiv=False, terminate_when_unhealthy=True
        )

    env = build(0)
    config = OnlineConfig(env="hopper", terminate_when_unhealthy=True)
    actor, _, loss, _, _ = _sac(config, env)
    return build, env, actor, loss


class _StateAction(nn.Module):
    def __init__(self, n_in: int) -> None:
        super().__init__()
        self.m = MLP(
            in_features=n_in,
            out_features=1,
            num_cells=[256, 256],
            activation_class=nn.ReLU,
        )

    def forward(self, observation, action):
        return self.m(torch.cat([observation, action], -1))


def _sota():
    def build(seed):
        env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
        env.set_seed(seed)
        return env

    env = build(0)
    spec = env.action_spec_unbatched
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = spec.shape[-1]
    params = TensorDictModule(
        nn.Sequential(
            MLP(
                in_features=obs_dim,
                out_features=2 * act_dim,
                num_cells=[256, 256],
                activation_class=nn.ReLU,
            ),
            NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1),
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        params,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": spec.space.low,
            "high": spec.space.high,
            "tanh_loc": False,
        },
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        _StateAction(obs_dim + act_dim), in_keys=["observation", "action"]
    )
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=1.0,
    )
    loss.make_value_estimator(gamma=0.99)
    return build, env, actor, loss


def main(variant: str, frames: int) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    build, env, actor, loss = {"package": _package, "sota": _sota}[variant]()
    optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
    target = SoftUpdate(loss, eps=0.995)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(frames), batch_size=256)
    collector = Collector(
        env,
        actor,
        frames_per_batch=BATCH_FRAMES,
        total_frames=frames,
        init_random_frames=RANDOM_FRAMES,
    )
    eval_env = build(10**6)

    def evaluate() -> float:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            returns = [
                eval_env.rollout(1000, actor, break_when_any_done=True)[
                    "next", "reward"
                ]
                .sum()
                .item()
                for _ in range(3)
            ]
        return sum(returns) / 3

    n, episode, returns, start = 0, 0.0, [], time.time()
    for batch in collector:
        n += batch.numel()
        rewards = batch["next", "reward"].squeeze(-1).tolist()
        for r, d in zip(
            rewards, batch["next", "done"].squeeze(-1).tolist(), strict=True
        ):
            episode += r
            if d:
                returns.append(episode)
                episode = 0.0
        buffer.extend(batch)
        stats = {}
        if n > RANDOM_FRAMES:
            for _ in range(batch.numel()):
                out = loss(buffer.sample())
                total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                optimizer.zero_grad()
                total.backward()
                optimizer.step()
                target.step()
            # an unused draw, kept so that the committed logs reproduce
            buffer.sample()
            stats = {
                k: round(out[k].item(), 3)
                for k in ("loss_actor", "loss_qvalue", "alpha", "entropy")
            }
        last = returns[-5:]
        line = {
            "frames": n,
            "train_ret": round(sum(last) / max(1, len(last)), 1),
            # episodes ended per 1,000 frames so far
            "ep_len": round(1000 * len(returns) / n, 1),
            **stats,
            "s": round(time.time() - start),
        }
        if n % EVAL_EVERY == 0:
            line["eval"] = round(evaluate(), 1)
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
