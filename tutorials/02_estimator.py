# %% [markdown]
# # Tutorial 2: the estimator, the CS divergence beside KL
#
# **What you will learn**
#
# 1. what `ccsd` computes: the conditional Cauchy-Schwarz divergence between
#    the transitions $p(s_{t+1} \mid s_t, a_t)$ of two sample sets (the paper's
#    Proposition 2), and its joint sibling `joint_csd` (MaxJDiv);
# 2. why a kernel CS divergence rather than a k-NN KL estimate (the paper's
#    Proposition 1 and Fig. 13): KL goes negative on small windows and
#    undefined on repeated states, CS does neither;
# 3. what `sigma` (kernel width) and `tau` (half the window) do to the reward;
# 4. why the package computes in the log domain: far-apart samples underflow
#    every kernel entry, and the naive formula returns `nan`;
# 5. the three ways a window can be cut into former and current (`split`).
#
# Everything here is pure tensor maths, no env: it runs in seconds.
# `TUTORIAL_SMALL=1` lowers the number of trials.

# %%
import os

import matplotlib.pyplot as plt
import torch

from torchrl_maxconddiv import ccsd, joint_csd, log_gaussian_kernel
from torchrl_maxconddiv.estimators import conditional_kl
from torchrl_maxconddiv.window import SPLITS, split_bounds, window_divergence

SMALL = os.environ.get("TUTORIAL_SMALL") == "1"
TRIALS = 20 if SMALL else 200
torch.manual_seed(0)


def transitions(n, shift=0.0, noise=0.3):
    """n transitions x = (s, a) -> y = s + a + noise, shifted by `shift`."""
    x = torch.randn(n, 2, dtype=torch.float64)
    y = x.sum(-1, keepdim=True) + shift + noise * torch.randn(n, 1, dtype=torch.float64)
    return x, y


# %% [markdown]
# ## 1. What `ccsd` computes
#
# With Gaussian kernels $K_{ji} = \exp(-\lVert x_j - x_i\rVert^2 / 2\sigma^2)$ on
# the inputs and $L_{ji}$ likewise on the outputs, for *former* samples $F$
# and *current* samples $C$:
#
# $$
# D = \log S_f - \log X_{fc} + \log S_c - \log X_{cf},\qquad
# S_f = \sum_{j \in F} \frac{\sum_{i \in F} K_{ji} L_{ji}}
#   {(\sum_{i \in F} K_{ji})^2},\quad
# X_{fc} = \sum_{j \in F} \frac{\sum_{i \in C} K_{ji} L_{ji}}
#   {\sum_{i \in F} K_{ji} \sum_{i \in C} K_{ji}}
# $$
#
# ($S_c$, $X_{cf}$ the same with the roles swapped; the estimator page has
# every term). It is zero for identical sets and grows as the conditional
# distributions move apart:

# %%
x_f, y_f = transitions(50)
for shift in (0.0, 0.5, 1.0, 2.0):
    x_c, y_c = transitions(50, shift)
    print(
        f"shift {shift}: ccsd {ccsd(x_f, y_f, x_c, y_c).item():.3f}   "
        f"joint_csd {joint_csd(x_f, y_f, x_c, y_c).item():.3f}"
    )
print("identical sets:", ccsd(x_f, y_f, x_f, y_f).item())

# %% [markdown]
# `ccsd` compares $p(y \mid x)$: moving the *inputs* alone (same dynamics,
# other states) changes the joint divergence more than the conditional
# one. That is the difference between MaxCondDiv and MaxJDiv.

# %%
x_c, y_c = transitions(50)
x_moved, y_moved = x_c + 1.0, y_c + 2.0  # same dynamics y = s + a, other states
print(f"ccsd      {ccsd(x_f, y_f, x_moved, y_moved).item():.3f}")
print(f"joint_csd {joint_csd(x_f, y_f, x_moved, y_moved).item():.3f}")

# %% [markdown]
# ## 2. CS beside a k-NN KL estimate
#
# The paper's Proposition 1 bounds the CS divergence by KL; its Fig. 13 shows
# a KL-based reward that jumps around. Here, the k-NN conditional KL of
# `torchrl_maxconddiv.estimators` (the `--method kl` baseline) and `ccsd` on
# many random pairs of windows with one fixed shift, for several window
# sizes: KL is often *negative* on small windows (a divergence cannot be) and
# its spread is larger; the CS estimate is always $\ge 0$.

# %%
sizes = [5, 10, 25, 50, 100]
cs_runs, kl_runs = [], []
for n in sizes:
    cs, kl = [], []
    for _ in range(TRIALS):
        x_f, y_f = transitions(n)
        x_c, y_c = transitions(n, 0.5)
        cs.append(ccsd(x_f, y_f, x_c, y_c).item())
        kl.append(conditional_kl(x_f, y_f, x_c, y_c, 1).item())
    cs_runs.append(cs)
    kl_runs.append(kl)
    kl_negative = sum(v < 0 for v in kl) / TRIALS
    cs_negative = sum(v < 0 for v in cs) / TRIALS
    print(f"n={n:3d}: KL < 0 in {kl_negative:4.0%} of trials, CS in {cs_negative:.0%}")

fig, axes = plt.subplots(1, 2, figsize=(9, 3), sharex=True)
axes[0].boxplot(cs_runs, tick_labels=sizes)
axes[0].set(title="ccsd", xlabel="samples per half (tau)")
axes[1].boxplot(kl_runs, tick_labels=sizes)
axes[1].axhline(0, color="grey", lw=0.5)
axes[1].set(title="k-NN conditional KL", xlabel="samples per half (tau)")
fig.tight_layout()
plt.show()

# %% [markdown]
# And on repeated states, which reward-free agents produce all the time (an
# agent pushing against a maze wall, or observations rounded to two decimals
# as in the paper's envs), k-NN distances are 0 and the KL estimate is
# undefined, while the kernel estimate stays finite:

# %%
x_f, y_f = transitions(25)
x_stuck = torch.zeros(25, 2, dtype=torch.float64)  # 25 copies of one transition
y_stuck = torch.zeros(25, 1, dtype=torch.float64)
print("KL  :", conditional_kl(x_f, y_f, x_stuck, y_stuck, 1).item())
print("ccsd:", ccsd(x_f, y_f, x_stuck, y_stuck).item())

# %% [markdown]
# ## 3. What `sigma` and `tau` do
#
# `sigma` is the scale at which two transitions count as "the same": far
# below the distances in the data every sample is alone and the divergence
# saturates; far above them every sample looks like every other and the
# divergence vanishes. The paper's Table 2 sets it per env (MountainCar 0.1,
# the maze and MuJoCo 1). `tau` is the number of samples per half: larger
# windows give a less noisy reward that reacts more slowly.

# %%
sigmas = [0.05, 0.1, 0.3, 1.0, 3.0, 10.0]
x_f, y_f = transitions(50)
x_c, y_c = transitions(50, 0.5)
values = [ccsd(x_f, y_f, x_c, y_c, s).item() for s in sigmas]
same = [ccsd(x_f, y_f, *transitions(50), s).item() for s in sigmas]

fig, axes = plt.subplots(1, 2, figsize=(9, 3))
axes[0].loglog(sigmas, values, marker="o", label="shift 0.5")
axes[0].loglog(sigmas, same, marker="o", label="same dynamics")
axes[0].set(xlabel="sigma", ylabel="ccsd", title="kernel width")
axes[0].legend()
spread = [torch.tensor(c).std().item() for c in cs_runs]
axes[1].plot(sizes, spread, marker="o")
axes[1].set(xlabel="tau", ylabel="std of ccsd over trials", title="window size")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 4. Why the log domain
#
# Written with plain kernels the estimator is a ratio of sums of
# $\exp(-d^2 / 2\sigma^2)$. Once the two halves lie more than about
# $38\sigma$ apart in float64 ($13\sigma$ in float32), every cross kernel
# underflows to 0 and the naive formula returns $\log 0 - \log 0$: `nan` or
# `inf`. This happens on real trajectories: MountainCar with $\sigma = 0.1$
# moves several $\sigma$ per step. `ccsd` works with log kernels
# (`log_gaussian_kernel`) and `logsumexp`, so it stays finite and grows with
# the distance.


# %%
def naive_ccsd(x_f, y_f, x_c, y_c, sigma=1.0):
    """The same formula with exp'd kernels, as a direct transcription would be."""

    def gram(a, b):
        return torch.exp(log_gaussian_kernel(a, b, sigma))

    k_ff, k_cc, k_fc, k_cf = (
        gram(a, b) for a, b in [(x_f, x_f), (x_c, x_c), (x_f, x_c), (x_c, x_f)]
    )
    l_ff, l_cc, l_fc, l_cf = (
        gram(a, b) for a, b in [(y_f, y_f), (y_c, y_c), (y_f, y_c), (y_c, y_f)]
    )
    s_f = ((k_ff * l_ff).sum(1) / k_ff.sum(1) ** 2).sum()
    s_c = ((k_cc * l_cc).sum(1) / k_cc.sum(1) ** 2).sum()
    x_fc = ((k_fc * l_fc).sum(1) / (k_ff.sum(1) * k_fc.sum(1))).sum()
    x_cf = ((k_cf * l_cf).sum(1) / (k_cc.sum(1) * k_cf.sum(1))).sum()
    return s_f.log() - x_fc.log() + s_c.log() - x_cf.log()


x_f, y_f = transitions(25)
x_c, y_c = transitions(25)
for gap in (0.0, 5.0, 20.0, 40.0, 100.0):
    naive = naive_ccsd(x_f, y_f, x_c + gap, y_c + gap).item()
    logd = ccsd(x_f, y_f, x_c + gap, y_c + gap).item()
    print(f"halves {gap:5.0f} sigma apart: naive {naive:12.4g}   ccsd {logd:12.4g}")

# %% [markdown]
# ## 5. Three ways to cut a window
#
# `MaxCondDivTransform(split=...)` (and `window.split_bounds`) cut a window of
# `n` transitions, oldest first, into former and current:
#
# - `"halves"` (the default, Proposition 2): the oldest `n // 2` against the
#   rest;
# - `"overlap"`: the oldest `n - 1` against all `n` (the overlapping
#   fractions of the paper's Fig. 1 caption);
# - `"newest"`: the oldest `n - 1` against the newest transition alone (the
#   narrative of Section 4.1; tutorial 3 shows how much this changes).

# %%
n = 10
for split in SPLITS:
    n_former, start = split_bounds(n, split)
    row = "".join("F" if i < n_former else "." for i in range(n))
    row2 = "".join("C" if i >= start else "." for i in range(n))
    print(f"{split:8s} former {row}   current {row2}")

# one window of 20 transitions with a change of dynamics after the 10th:
x1, y1 = transitions(10)
x2, y2 = transitions(10, 1.0)
window = torch.cat([torch.cat([x1, y1], -1), torch.cat([x2, y2], -1)])[None]
lengths = torch.tensor([20])
for split in SPLITS:
    reward = window_divergence(window, lengths, 2, ccsd, split=split)
    print(f"split={split!r:10s} reward {reward.item():.3f}")

# %% [markdown]
# ## What to read next
#
# - [The estimator page](../../estimator.md): every term, the derivation,
#   and where the paper's formulas and code disagree.
# - [Fast CCSD](../../fast.md): how the transform updates this in
#   $O(\tau d)$ per step instead of recomputing it.
# - Tutorial 3: the thought experiment, where the choice of split decides
#   the picture.
