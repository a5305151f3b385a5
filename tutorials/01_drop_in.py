# %% [markdown]
# # Tutorial 1: MaxCondDiv in a TorchRL pipeline
#
# **What you will learn**
#
# 1. how to add `MaxCondDivTransform` to an existing `GymEnv` + `Collector`
#    pipeline, and where its reward appears (`("next", "intrinsic_reward")`);
# 2. what the intrinsic reward looks like along a rollout, and that its first
#    steps are zero until the window fills;
# 3. how to mix it with the task reward (`beta`: $r_E + \beta r_I$) or replace
#    the task reward with it (`replace_reward=True`, reward-free training);
# 4. that TorchRL's `GAE` and `ClipPPOLoss` then train on it unchanged: a few
#    PPO updates on Pendulum.
#
# Set `TUTORIAL_SMALL=1` for the small budget (what CI and the docs build
# run, a few seconds); without it the PPO part trains for 20 batches.

# %%
import os

import matplotlib.pyplot as plt
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, RewardSum, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
FRAMES_PER_BATCH = 200 if SMALL else 1000
BATCHES = 3 if SMALL else 20
torch.manual_seed(0)

# %% [markdown]
# ## 1. Add the transform to an env
#
# `MaxCondDivTransform(tau, sigma)` keeps, per env, a window of the episode's
# last `2 tau` transitions $(s_t, a_t, s_{t+1})$ and after every step writes the
# conditional Cauchy-Schwarz divergence between the window's older half and
# its newer half. The env's own reward is left where it is.

# %%
env = TransformedEnv(GymEnv("Pendulum-v1"), MaxCondDivTransform(tau=25, sigma=1.0))
env.set_seed(0)
check_env_specs(env)  # the new reward entry is declared in the specs
print(env.full_reward_spec)

# %% [markdown]
# A rollout with a random policy: the reward sits beside the env's reward.
# It is 0 for the first step of an episode (a window of one transition has no
# two halves) and grows noisy-positive as the halves fill.

# %%
rollout = env.rollout(200)
intrinsic = rollout["next", "intrinsic_reward"].squeeze(-1)
extrinsic = rollout["next", "reward"].squeeze(-1)
print(rollout)

fig, axes = plt.subplots(1, 2, figsize=(9, 3))
axes[0].plot(intrinsic)
axes[0].set(title="intrinsic reward (MaxCondDiv)", xlabel="step")
axes[1].plot(extrinsic, color="tab:orange")
axes[1].set(title="Pendulum's own reward", xlabel="step")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 2. Mix it with the task reward, or replace it
#
# Two reward modes rewrite `("next", "reward")`, the key every TorchRL loss
# reads, and keep the env's reward under `("next", "extrinsic_reward")`:
#
# - `beta=0.1`: `reward = r_E + 0.1 r_I` (the paper's eq. 8);
# - `replace_reward=True`: `reward = r_I` (reward-free exploration).
#
# With two reward entries `env.reward_key` (singular) raises in TorchRL, so
# name keys explicitly, e.g. `RewardSum(in_keys=["extrinsic_reward"])`.

# %%
mixed_env = TransformedEnv(
    GymEnv("Pendulum-v1"),
    Compose(
        MaxCondDivTransform(tau=25, sigma=1.0, beta=0.1),
        RewardSum(in_keys=["extrinsic_reward"], out_keys=["episode_extrinsic"]),
    ),
)
mixed_env.set_seed(0)
data = mixed_env.rollout(100)
nxt = data["next"]
assert torch.allclose(
    nxt["reward"], nxt["extrinsic_reward"] + 0.1 * nxt["intrinsic_reward"]
)
print("reward = extrinsic + 0.1 * intrinsic at every step")
print(f"extrinsic return so far: {nxt['episode_extrinsic'][-1].item():.1f}")

# %% [markdown]
# ## 3. A few reward-free PPO updates
#
# The same pipeline as any TorchRL PPO script: the paper's observation noise
# first (`RoundTransform(2)`: observations and actions rounded to two
# decimals), then the intrinsic reward, which replaces the reward. The
# collector, `GAE` and `ClipPPOLoss` are TorchRL's, unchanged.

# %%
train_env = TransformedEnv(
    GymEnv("Pendulum-v1"),
    Compose(RoundTransform(2), MaxCondDivTransform(25, 1.0, replace_reward=True)),
)
train_env.set_seed(0)

actor = ProbabilisticActor(
    TensorDictModule(
        nn.Sequential(
            nn.Linear(3, 64), nn.Tanh(), nn.Linear(64, 2), NormalParamExtractor()
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    ),
    spec=train_env.action_spec,
    in_keys=["loc", "scale"],
    distribution_class=TanhNormal,
    distribution_kwargs={"low": -2.0, "high": 2.0},
    return_log_prob=True,
)
critic = ValueOperator(
    nn.Sequential(nn.Linear(3, 64), nn.Tanh(), nn.Linear(64, 1)),
    in_keys=["observation"],
)
collector = Collector(
    train_env,
    actor,
    frames_per_batch=FRAMES_PER_BATCH,
    total_frames=FRAMES_PER_BATCH * BATCHES,
    auto_register_policy_transforms=False,
)
advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
loss = ClipPPOLoss(actor, critic, entropy_coeff=1e-2)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)

history = []
for batch in collector:
    nxt = batch["next"]
    assert torch.equal(nxt["reward"], nxt["intrinsic_reward"])  # the objective
    history.append(
        (nxt["intrinsic_reward"].mean().item(), nxt["extrinsic_reward"].mean().item())
    )
    with torch.no_grad():
        advantage(batch)
    for _ in range(4):  # epochs
        for minibatch in batch.reshape(-1)[torch.randperm(batch.numel())].split(64):
            out = loss(minibatch)
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
            optim.step()
collector.shutdown()

for i, (r_i, r_e) in enumerate(history):
    print(f"batch {i}: intrinsic {r_i:.4f}   extrinsic (logged only) {r_e:.2f}")

# %%
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot([h[0] for h in history], marker="o")
ax.set(xlabel="batch", ylabel="mean intrinsic reward", title="reward-free PPO")
fig.tight_layout()
plt.show()

# %% [markdown]
# A few updates do not explore much yet; tutorials 4 and 5 train long enough
# to see the visited states change.
#
# ## What to read next
#
# - [The transform](../../transform.md): keys, reward modes, where the window
#   lives, resets, batched envs and collectors.
# - Tutorial 2: what the reward computes (the CS divergence, `sigma`, `tau`).
# - Tutorial 4: reward-free DQN on MountainCar, against a random policy.
