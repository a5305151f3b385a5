#!/usr/bin/env bash
# The MuJoCo comparison of the baselines issue on ENV (hopper, halfcheetah,
# ant): PPO (Table 3's; PPOConfig's default variant, "paper" since the
# paper's PPO was built, "tanh_normal" with 4 envs before) on each intrinsic
# reward and the random baseline, seeds 0-2, FRAMES (default 100,000) frames
# each, a 10,000-step evaluation (Fig. 5's), in two halves side by side
# (scripts/compare_halves.sh; OUT, SET and SEEDS as there).
#   bash scripts/compare_mujoco.sh hopper
#   SET="variant=tanh_normal num_envs=4" bash scripts/compare_mujoco.sh hopper
#   FRAMES=50000 OUT=results/compare/hopper-paper-ppo bash scripts/compare_mujoco.sh hopper
set -euo pipefail
env_name=${1:?usage: compare_mujoco.sh ENV}
export FRAMES=${FRAMES:-100000}
export FIRST=${FIRST:-random maxconddiv msee}
export SECOND=${SECOND:-rnd icm}
exec bash "$(dirname "$0")/compare_halves.sh" "$env_name" 10000
