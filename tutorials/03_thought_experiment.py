# %% [markdown]
# # Tutorial 3: the thought experiment
#
# **What you will learn**
#
# 1. the paper's Section 4.1: an agent in an open 2-D world picks, at every
#    step, the unit move that maximises its objective (a greedy "retrospective
#    step"); four objectives are compared: random, MaxEnt (entropy of the
#    visited states), MaxJDiv (joint CS divergence of the window) and
#    MaxCondDiv (conditional CS divergence);
# 2. how to run it with `run_thought_experiment` (the function behind
#    `maxconddiv thought-experiment`) and draw the "fireworks" figure;
# 3. what our result says about the paper's Fig. 2: with the window cut into
#    halves, as Section 3.1 and `MaxCondDivTransform` define it, MaxCondDiv
#    does **not** go out radially; comparing each candidate move with the
#    whole earlier window (`split="newest"`) gives the paper's picture.
#
# `TUTORIAL_SMALL=1` runs 6 trials of 60 steps per policy (seconds);
# without it the paper's 100 trials of 200 steps (about a minute per split).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from torchrl_maxconddiv.experiments.thought_experiment import (
    POLICIES,
    START,
    run_thought_experiment,
)

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
TRIALS, STEPS = (6, 60) if SMALL else (100, 200)

# %% [markdown]
# ## 1. Run it, window cut into halves
#
# Every trial starts at `START`; the greedy policies score 16 candidate
# directions per step with Table 2's $\sigma = 1$ and a window of $2\tau = 50$
# transitions, $x = (s_t, a_t)$, $y = s_{t+1}$.

# %%
halves = run_thought_experiment(trials=TRIALS, steps=STEPS, split="halves")


def summary(result):
    for policy in POLICIES:
        m = result["metrics"][policy]
        print(
            f"{policy:11s} final distance {m['final_distance_mean']:7.1f}   "
            f"radialness {m['radialness_mean']:.2f}"
        )


summary(halves)

# %% [markdown]
# "Radialness" is the final distance over the path length (1: a straight
# line out, 0: back where it started).
#
# ## 2. The fireworks figure
#
# Each trial's path from the start, one panel per policy, on the same axes:


# %%
def fireworks(result, title):
    trajectories = result["trajectories"]
    reach = max(np.abs(t - START).max() for t in trajectories.values())
    fig, axes = plt.subplots(1, len(POLICIES), figsize=(13, 3.4))
    for ax, policy in zip(axes, POLICIES, strict=True):
        for path in trajectories[policy]:
            ax.plot(path[:, 0], path[:, 1], lw=0.6)
        ax.plot(*START, "k+", ms=10)
        ax.set(title=policy, aspect="equal")
        ax.set_xlim(START[0] - reach, START[0] + reach)
        ax.set_ylim(START[1] - reach, START[1] + reach)
    fig.suptitle(title)
    fig.tight_layout()
    plt.show()


fireworks(halves, 'split="halves": former = older half, current = newer half')

# %% [markdown]
# With halves, greedy MaxCondDiv turns back and forth: once the newer half
# holds straight moves, the move that most changes the *dynamics* between
# the halves is a turn. MaxJDiv, which compares the joint distribution of
# (state, action, next state), is rewarded for new *states* and goes out.
#
# ## 3. The paper's reading: the new move against the window
#
# Section 4.1's narrative compares each candidate move with the buffer of
# earlier ones. That is `split="newest"`: former = the earlier transitions,
# current = the candidate alone.

# %%
newest = run_thought_experiment(trials=TRIALS, steps=STEPS, split="newest")
summary(newest)
fireworks(newest, 'split="newest": former = earlier moves, current = the candidate')

# %% [markdown]
# Now MaxCondDiv goes out radially, like the paper's Fig. 2, and MaxJDiv does
# not. At the full budget (100 trials of 200 steps) the committed results
# are: halves, MaxCondDiv 16.2 from the start and MaxJDiv 164.1; newest,
# MaxCondDiv 187.4 (radialness 0.94) and MaxJDiv 25.9. So the figure depends
# on a choice the paper's method section does not make: the transform's
# `split` parameter exposes it.
#
# ## What to read next
#
# - [The thought experiment page](../../thought_experiment.md): the exact
#   set-up, ties, timing and the ablations.
# - [Results](../../results.md): every claim of the paper against our runs.
# - Tutorial 2, section 5: the three splits on one window.
