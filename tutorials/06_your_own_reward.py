# %% [markdown]
# # Tutorial 6: bring your own intrinsic reward
#
# **What you will learn**
#
# 1. the package's reward contract, `IntrinsicRewardTransform`: you write how
#    one step's reward is computed and what per-env state it keeps; keys,
#    specs, the reward modes (`replace_reward`, `beta`), partial resets and
#    input checks come from the base class;
# 2. how to check a new reward the way TorchRL checks transforms
#    (`check_env_specs`, a batched env, the trajectory form against the
#    env-side form);
# 3. how to register it as a `--method` of the trainers and run it in
#    `compare` against MaxCondDiv and the random policy, with a summary and
#    its figures.
#
# The example reward is deliberately simple: the distance of the next state
# from the state the episode started in, $r_t = \lVert s_{t+1} - s_0 \rVert$
# ("go far"). `TUTORIAL_SMALL=1` runs `compare` with one seed and 1,000
# frames per run (seconds); without it three seeds of 20,000 frames.

# %%
import logging
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import IntrinsicRewardTransform
from torchrl_maxconddiv.experiments.compare import compare
from torchrl_maxconddiv.trainers.rewards import (
    REWARDS,
    IntrinsicReward,
    register_method,
)

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
OUT = Path(os.environ.get("TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial6-"))
logging.getLogger("torchrl").setLevel(logging.WARNING)


# %% [markdown]
# ## 1. The contract
#
# A subclass of `IntrinsicRewardTransform` implements four methods:
#
# - `_intrinsic_step(td, next_td)`: one reward per env (`[*batch]`) for this
#   step; updates the state;
# - `_state_batch_shape()`: the env batch shape of the state held (`None`
#   while none is held);
# - `_reset_state(reset)`: forgets the state of the envs where the mask
#   `reset` is True;
# - `_intrinsic_trajectory(td, next_td)`: the rewards `[..., T]` of whole
#   trajectories from a fresh state (the `forward` used on replay-buffer
#   samples).
#
# It reads inputs with the base class's helpers (`self._features(td, where)`
# for the observation keys, `self._action(td)`, `self._done(next_td)`,
# `self._check_finite(...)`), and returns the reward: the base class writes
# it to `("next", out_key)` and applies the reward mode. Per-env state lives
# in registered buffers, so `state_dict()` and `.to()` work.


# %%
class DistanceFromStartTransform(IntrinsicRewardTransform):
    """Reward ``||s_{t+1} - s_0||``: how far the episode has gone from its start.

    Keyword Args: the reward contract's (see ``IntrinsicRewardTransform``).
    """

    _name = "DistanceFromStartTransform"

    def __init__(self, **contract) -> None:
        super().__init__(**contract)
        self.register_buffer("_start", torch.zeros(0))  # [*batch, d]
        self.register_buffer("_has_start", torch.zeros(0, dtype=torch.bool))

    def _intrinsic_step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        state = self._features(tensordict, "step's input")
        next_state = self._features(next_tensordict, "next")
        self._check_finite(observation=state, next_observation=next_state)
        batch = next_tensordict.batch_size
        if self._has_start.shape != batch:  # first step: the state's shape
            self._start = torch.zeros_like(state)
            self._has_start = torch.zeros(batch, dtype=torch.bool)
        new = ~self._has_start  # envs at their episode's first step
        self._start[new] = state[new]
        self._has_start[new] = True
        return (next_state - self._start).norm(dim=-1)

    def _state_batch_shape(self) -> torch.Size | None:
        return self._has_start.shape if self._has_start.numel() else None

    def _reset_state(self, reset: Tensor) -> None:
        self._has_start[reset] = False

    def _intrinsic_trajectory(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        states = self._features(tensordict, "input")  # [..., T, d]
        next_states = self._features(next_tensordict, "next")
        done = self._done(next_tensordict).reshape(tensordict.batch_size)
        start = states[..., 0, :]
        rewards = []
        for t in range(tensordict.batch_size[-1]):
            rewards.append((next_states[..., t, :] - start).norm(dim=-1))
            if t + 1 < tensordict.batch_size[-1]:  # a new episode starts at t + 1
                ended = done[..., t, None]
                start = torch.where(ended, states[..., t + 1, :], start)
        return torch.stack(rewards, -1)


# %% [markdown]
# ## 2. Check it
#
# On one env, with TorchRL's spec check, and on a batched env. The reward is
# declared in the specs by the base class:

# %%
env = TransformedEnv(GymEnv("Pendulum-v1"), DistanceFromStartTransform())
env.set_seed(0)
check_env_specs(env)
rollout = env.rollout(100)
print(rollout["next", "intrinsic_reward"][:5].squeeze(-1))

batched = TransformedEnv(
    SerialEnv(2, lambda: GymEnv("Pendulum-v1")),
    DistanceFromStartTransform(replace_reward=True),
)
check_env_specs(batched)
data = batched.rollout(50)
assert torch.equal(data["next", "reward"], data["next", "intrinsic_reward"])
print("batched:", data["next", "reward"].shape)

# %% [markdown]
# The trajectory form (what `forward` computes, e.g. on replay-buffer
# samples) must give the same rewards as the env-side steps. Here on a
# MountainCar rollout that crosses episode ends (`max_episode_steps=40`):

# %%
short = TransformedEnv(
    GymEnv("MountainCar-v0", max_episode_steps=40), DistanceFromStartTransform()
)
short.set_seed(0)
steps = short.rollout(120, break_when_any_done=False)
stepped = steps["next", "intrinsic_reward"].clone()
again = DistanceFromStartTransform()(steps.exclude(("next", "intrinsic_reward")))
torch.testing.assert_close(again["next", "intrinsic_reward"], stepped)
print("episode ends:", int(steps["next", "done"].sum()), "- trajectory form agrees")

fig, ax = plt.subplots(figsize=(6, 2.5))
ax.plot(stepped.squeeze(-1))
ax.set(xlabel="step", ylabel="reward", title="distance from the episode's start")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 3. Register it as a `--method`
#
# A `--method` is one builder in `trainers.rewards.REWARDS`:
# `(config, probe env) -> IntrinsicReward(transform, loss=None, optimizer=None)`
# (a learned reward, like ICM or RND, also returns its `LossModule` and
# optimiser, which the loop trains on every batch). `register_method` adds it
# to `REWARDS` and its name to `METHODS`, the names `train`, `compare` and the
# command line accept.


# %%
def build_distance(config, probe) -> IntrinsicReward:
    return IntrinsicReward(DistanceFromStartTransform(replace_reward=True))


if "distance" not in REWARDS:  # (a notebook cell may run twice)
    register_method("distance", build_distance)

# %% [markdown]
# ## 4. Run it in `compare`
#
# `compare(env, methods, seeds, out, options=...)` (the function behind
# `maxconddiv compare`) trains every method at every seed with the same
# options, and writes `summary.md`, `summary.json`, `summary.csv`, the
# learning curves (`curves.png`) and every method's visits (`visits.png`).
# Running it again continues an interrupted comparison.

# %%
if SMALL:
    seeds, options = (
        [0],
        dict(
            frames=1000,
            init_random_frames=300,
            eps_decay_frames=800,
            eval_steps=1000,
            checkpoint_every=1000,
            checkpoint_eval_steps=0,
        ),
    )
else:
    seeds, options = [0, 1, 2], dict(frames=20000)
options["progress_every"] = 0
summary = compare(
    "mountaincar",
    ["distance", "maxconddiv", "random"],
    seeds,
    OUT / "compare",
    options=options,
    progress=print,
)
print((OUT / "compare" / "summary.md").read_text())

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
for ax, name in zip(axes, ("curves.png", "visits.png"), strict=True):
    ax.imshow(plt.imread(OUT / "compare" / name))
    ax.set_axis_off()
fig.tight_layout()
plt.show()

# %% [markdown]
# "Go far from the start" is a strong hint on MountainCar, whose interesting
# states are far from the valley floor; on the maze it is a poor one. That is
# the point of MaxCondDiv: it asks for new *dynamics* rather than new
# positions, with no knowledge of the env.
#
# ## What to read next
#
# - [Architecture](../../architecture.md): where a new reward, a new compute
#   path or a new env goes, and who imports whom.
# - [Baselines](../../baselines.md): the package's other rewards on the same
#   contract (RE3, RISE, ICM, RND, k-NN KL, CMMD) and how they compare.
# - The source of `torchrl_maxconddiv/knn_rewards.py`: a short reward on the
#   contract with a per-env memory.
