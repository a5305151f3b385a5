#!/usr/bin/env bash
# The MuJoCo comparison of the baselines issue on ENV (hopper, halfcheetah,
# ant): PPO (Table 3's, as trained today) on each intrinsic reward and the
# random baseline, seeds 0-2, FRAMES (default 100,000) frames each, a
# 10,000-step evaluation (Fig. 5's), in two halves side by side
# (scripts/compare_halves.sh).
#   bash scripts/compare_mujoco.sh hopper
set -euo pipefail
env_name=${1:?usage: compare_mujoco.sh ENV}
export FRAMES=${FRAMES:-100000}
export FIRST=${FIRST:-random maxconddiv msee}
export SECOND=${SECOND:-rnd icm}
exec bash "$(dirname "$0")/compare_halves.sh" "$env_name" 10000
