# %% [markdown]
# # Tutorial 4: MountainCar without rewards
#
# **What you will learn**
#
# 1. how to train the paper's reward-free agent with the package's trainer:
#    DQN on the MaxCondDiv reward alone (`default_config` + `train`, the
#    functions behind `maxconddiv train`), and the random policy with the same
#    budget and evaluation;
# 2. what a run folder holds (`config.json`, logs, `metrics.json`,
#    the evaluation states) and how to read it back;
# 3. how to compare the two: visited cells of the 12 x 11 (position,
#    velocity) grid, entropy, and how often the car reaches the flag at
#    position 0.5 within 400 steps; the two heatmaps side by side.
#
# MountainCar's own reward is never used: the transform replaces it
# (`replace_reward=True`), and the env's episodes are long (the package's
# "long MountainCar") so that exploring, not the time limit, decides what is
# visited. `TUTORIAL_SMALL=1` trains 2,000 frames (a few seconds, too few to
# learn much: the numbers below then say little); without it 20,000, the
# `make demo` budget (about 3 minutes on 2 cores).

# %%
import dataclasses
import json
import logging
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from torchrl_maxconddiv.evaluation import EVAL_GRIDS, MOUNTAINCAR_FLAG, visit_counts
from torchrl_maxconddiv.trainers import (
    RunFolder,
    config_class,
    config_from_dict,
    default_config,
    train,
)
from torchrl_maxconddiv.trainers.logs import read_scalars
from torchrl_maxconddiv.trainers.run_folder import EVAL_STATES, load_episodes

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
OUT = Path(os.environ.get("TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial4-"))
if SMALL:
    budget = dict(
        frames=2000,
        init_random_frames=500,
        eps_decay_frames=1500,
        eval_steps=1000,
        checkpoint_every=1000,
        checkpoint_eval_steps=0,
    )
else:
    budget = dict(frames=20000)  # the defaults otherwise (docs/training.md)
logging.getLogger("torchrl").setLevel(logging.WARNING)


print("runs go to", OUT)

# %% [markdown]
# ## 1. Two runs, one budget
#
# `default_config(env, method, **options)` gives the paper's settings for the
# env (DQN for MountainCar, with Table 2's $\sigma = 0.1$ and $2\tau = 400$);
# `"random"` is the random baseline with the same budget, whose env still
# computes the MaxCondDiv reward so that the logs compare like with like.
# `train` writes a run folder and returns its metrics. On the command line
# this is `maxconddiv train --env mountaincar --frames 20000` (and
# `--method random`).

# %%
metrics = {}
for method in ("maxconddiv", "random"):
    # the random baseline takes only the options it has (not DQN's)
    names = {f.name for f in dataclasses.fields(config_class("mountaincar", method))}
    options = {k: v for k, v in budget.items() if k in names}
    config = default_config("mountaincar", method, progress_every=0, **options)
    metrics[method] = train(config, OUT / method)

for method, m in metrics.items():
    print(
        f"{method:11s} visited cells {m['visited_cells']:3d} / {m['n_cells']}, "
        f"entropy {m['entropy']:.2f}, flag rate {m['flag_rate']:.2f}"
    )

# %% [markdown]
# ## 2. What the run folder holds

# %%
folder = RunFolder(OUT / "maxconddiv")
print(sorted(p.name for p in folder.path.iterdir()))
saved = folder.read_config()
print("algorithm:", saved["algorithm"])
print({k: saved["config"][k] for k in ("frames", "gamma", "sigma", "tau", "seed")})
print("sigma, tau used:", config_from_dict(saved).ccsd())
print(json.dumps({k: metrics["maxconddiv"][k] for k in ("frames", "train_seconds")}))

# %% [markdown]
# ## 3. Heatmaps side by side
#
# The final evaluation runs each policy for `eval_steps` steps (ignoring
# `done`) and keeps its states; the metrics count their cells on the env's
# evaluation grid. Here they are as $\log(1 + \text{visits})$ on the same
# axes, with the flag as a dashed line. MaxCondDiv's policy should spread to
# high speeds and both hills; the random one stays near the valley floor.

# %%
grid = EVAL_GRIDS["mountaincar"]
counts = {
    method: np.log1p(
        visit_counts(np.concatenate(load_episodes(OUT / method / EVAL_STATES)), grid)
    )
    for method in metrics
}
top = max(c.max() for c in counts.values())
fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
for ax, (method, c) in zip(axes[:2], counts.items(), strict=True):
    image = ax.imshow(
        c.T,
        origin="lower",
        extent=(grid.lows[0], grid.highs[0], grid.lows[1], grid.highs[1]),
        aspect="auto",
        vmin=0,
        vmax=top,
    )
    ax.axvline(MOUNTAINCAR_FLAG, color="white", ls="--", lw=1)
    ax.text(MOUNTAINCAR_FLAG, grid.highs[1], " flag", color="white", va="top")
    ax.set(title=method, xlabel="position", ylabel="velocity")
fig.colorbar(image, ax=axes[1], label="log(1 + visits)")

# the learning curves: distinct cells of the training data so far
for method in metrics:
    steps, values = read_scalars(RunFolder(OUT / method))["train/visited_cells"]
    axes[2].plot(steps, values, label=method)
axes[2].set(xlabel="frames", ylabel="visited cells (training)", title="training")
axes[2].legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# `maxconddiv plot runs/a runs/b` draws the same figure
# (`side_by_side.png`) for any runs of one env, and `maxconddiv compare`
# trains several methods at several seeds with confidence intervals
# (tutorial 6).
#
# At the full budget and three seeds (`bash scripts/mountaincar_default.sh`)
# MaxCondDiv visited 94 / 65 / 101 of the 132 cells and random 41 / 42 / 26;
# the flag was reached at one seed of three
# ([results](../../results.md)).
#
# ## What to read next
#
# - [Training](../../training.md): every option of the trainers, the run
#   folder, checkpoints and exact resume.
# - [Evaluation](../../evaluation.md): how visited cells, entropy and the
#   flag rate are computed.
# - Tutorial 5: the same question on MuJoCo's Hopper with PPO, against RND.
