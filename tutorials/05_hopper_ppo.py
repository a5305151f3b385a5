# %% [markdown]
# # Tutorial 5: MuJoCo (Hopper) with PPO
#
# **What you will learn**
#
# 1. how to train the paper's MuJoCo agent without rewards: PPO with Table
#    3's hyper-parameters on the MaxCondDiv reward alone (`default_config` +
#    `train`), and which `PPOConfig` fields set the budget;
# 2. what the run folder's metrics and figures say about one run;
# 3. how to run it against the random policy and RND (a learned novelty
#    reward, TorchRL's `RNDTransform`) with `compare`, and draw the visited
#    states of the three side by side on Hopper's evaluation grid (root x
#    against root x velocity).
#
# Hopper's own reward (moving forward, staying healthy, the control cost) is
# never used: the transform replaces it (`replace_reward=True`), and the
# episodes never end early (`terminate_when_unhealthy=False`), so a fallen
# Hopper keeps exploring until the 1,000-step time limit.
#
# `TUTORIAL_SMALL=1` trains 2,000 frames per run with 32-wide networks
# (seconds each): **this shows the mechanics, not the result**; four PPO
# batches teach the policy next to nothing, and the numbers below then say
# little. Without it 100,000 frames per run with Table 3's networks and a
# 10,000-step evaluation, the budget of `bash scripts/compare_mujoco.sh
# hopper` at one seed (about 10 minutes on 2 cores).

# %%
import logging
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from torchrl_maxconddiv.evaluation import EVAL_GRIDS, visit_counts
from torchrl_maxconddiv.experiments.compare import compare, run_folder
from torchrl_maxconddiv.trainers import RunFolder, default_config, train
from torchrl_maxconddiv.trainers.run_folder import EVAL_STATES, load_episodes

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
OUT = Path(os.environ.get("TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial5-"))
if SMALL:
    budget = dict(
        frames=2000,
        num_envs=2,
        traj_length=250,  # a batch: 2 x 250 frames (Table 3: 1,000 per env)
        num_epochs=1,
        hidden=32,
        reward_hidden=32,  # RND's networks
        eval_steps=1000,
        checkpoint_eval_steps=0,
    )
else:
    budget = dict(frames=100_000)  # the defaults otherwise (docs/training.md)
budget["progress_every"] = 0
logging.getLogger("torchrl").setLevel(logging.WARNING)

print("runs go to", OUT)

# %% [markdown]
# ## 1. The config
#
# `default_config("hopper", method, **options)` gives PPO with Table 3's
# hyper-parameters (`PPOConfig`) and Table 2's MaxCondDiv window for Hopper
# ($\sigma = 1$, $2\tau = 400$). A PPO batch is `traj_length` steps of each
# of the `num_envs` sub-envs (Table 3: 1,000, one whole episode), each batch
# is used for `num_epochs` passes of minibatches of `minibatch_size`; the
# actor and critic have `num_layers` linear layers of width `hidden`. The
# PPO itself is `variant="paper"`, the public PPO whose option names Table 3
# uses (a Gaussian policy with a state-independent std, normalised
# observations, the reward / 10, one env; every behaviour is listed in
# [Training](../../training.md)); `variant="tanh_normal"` is the package's
# first PPO. On the command line this is
# `maxconddiv train --env hopper --frames 100000`
# (`--set traj_length=250` and so on for the other fields).

# %%
config = default_config("hopper", "maxconddiv", **budget)
print(type(config).__name__, "sigma, tau:", config.ccsd())
print(
    {
        k: getattr(config, k)
        for k in ("frames", "num_envs", "traj_length", "num_epochs", "hidden")
    },
)
print("frames per batch:", config.traj_length * config.num_envs)

# %% [markdown]
# ## 2. One reward-free PPO run
#
# `train(config, folder)` writes a run folder and returns the final metrics.
# We put the run where `compare` (section 3) looks for MaxCondDiv's seed-0
# run, so that `compare` reads it instead of training it again.

# %%
COMPARE = OUT / "compare"
metrics = train(config, run_folder(COMPARE, "maxconddiv", 0))
folder = RunFolder(run_folder(COMPARE, "maxconddiv", 0))
print(sorted(p.name for p in folder.path.iterdir()))
print(
    f"visited cells {metrics['visited_cells']} / {metrics['n_cells']}, "
    f"entropy {metrics['entropy']:.2f}, "
    f"forward {metrics['forward']:.2f}, backward {metrics['backward']:.2f}, "
    f"{metrics['frames_per_second']:.0f} frames/s"
)

# %% [markdown]
# The run's own figures: the learning curves (visited cells of the training
# data, intrinsic return per episode) and the final evaluation's visits on
# the grid. `forward` and `backward` are the largest displacements of the
# root x from the episode's start.

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
for ax, name in zip(axes, ("learning_curves.png", "states.png"), strict=True):
    ax.imshow(plt.imread(folder.path / "figures" / name))
    ax.set_axis_off()
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 3. Against random and RND
#
# `compare(env, methods, seeds, out, options=...)` (`maxconddiv compare`)
# trains every method at every seed with the same options: `"rnd"` is the
# same PPO on TorchRL's random network distillation reward (its predictor
# trained by `RNDLoss` on every batch), `"random"` uniform random actions
# (it takes only the options it has: not PPO's). MaxCondDiv's run is found
# finished and read.

# %%
summary = compare(
    "hopper", ["maxconddiv", "random", "rnd"], [0], COMPARE, options=budget
)
print((COMPARE / "summary.md").read_text())

# %% [markdown]
# ## 4. Visited states side by side
#
# Each run's final evaluation keeps its states (`evaluation_states.npz`).
# Hopper's grid is Hazan et al.'s: root x (`qpos[0]`, in $[-15, 15]$)
# against root x velocity (`qvel[0]`, in $[-5, 5]$), 20 x 15 cells
# ([evaluation](../../evaluation.md)). Here are $\log(1 + \text{visits})$
# of the three methods on the same axes and colour scale.

# %%
grid = EVAL_GRIDS["hopper"]
methods = summary["methods"]
counts = {}
for method in methods:
    episodes = load_episodes(run_folder(COMPARE, method, 0) / EVAL_STATES)
    counts[method] = np.log1p(visit_counts(np.concatenate(episodes), grid))
top = max(c.max() for c in counts.values())
fig, axes = plt.subplots(1, len(methods), figsize=(14, 3.8), sharey=True)
for ax, method in zip(axes, methods, strict=True):
    image = ax.imshow(
        counts[method].T,
        origin="lower",
        extent=(grid.lows[0], grid.highs[0], grid.lows[1], grid.highs[1]),
        aspect="auto",
        vmin=0,
        vmax=top,
    )
    cells = summary["per_method"][method]["visited_cells"]["mean"]
    ax.set(title=f"{method}: {cells:.0f} cells", xlabel="root x")
axes[0].set_ylabel("root x velocity")
fig.colorbar(image, ax=axes, label="log(1 + visits)")
plt.show()

# %% [markdown]
# With the small budget the pictures differ by a few cells around the start,
# and which method comes first changes from seed to seed: two thousand
# frames are four PPO batches, and the policies barely move from their
# random initialisation. The result needs the full budget and several
# seeds. In the committed sweep (the `tanh_normal` PPO, `results/mujoco-250k`,
# 252,000 frames per run, a quarter of the paper's 1,000,000) MaxCondDiv's
# policy visited more of Hopper's grid than random at every seed: 52.7 cells
# (76 / 32 / 50) against 19.7 (16 / 18 / 25), entropy 2.95 against 1.64
# ([results](../../results.md)). `OUT=results/compare/hopper-100k bash
# scripts/compare_mujoco.sh hopper` runs this tutorial's comparison at its
# full size (random, MaxCondDiv, MSEE, RND and ICM, seeds 0-2, 100,000 frames
# each, into that folder; `results/compare/hopper/` holds the paper's PPO at
# 250,000 frames).
#
# ## What to read next
#
# - [Results](../../results.md): the MuJoCo sweep, and why PPO with Table
#   3's settings does not optimise the reward on HalfCheetah and Ant
#   (`normalize_advantage`).
# - [Training](../../training.md): every `PPOConfig` field, the run folder,
#   checkpoints and exact resume.
# - [Baselines](../../baselines.md): RND and the package's other rewards.
# - Tutorial 6: write your own intrinsic reward and run it in `compare`.
