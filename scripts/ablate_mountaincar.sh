#!/usr/bin/env bash
# Issue 13 section 3 on MountainCar: MaxCondDiv's DQN with a non-episodic
# intrinsic return (terminal_as_truncation) and with the reward scaled by its
# running std (reward_norm=std), each at seeds 0-2, 50,000 frames, a
# 10,000-step evaluation, as results/compare/mountaincar's maxconddiv row.
# Writes results/ablations/mountaincar-{truncation,reward-std}/.
set -euo pipefail
cd "$(dirname "$0")/.."
common=(--env mountaincar --seeds 0 1 2 --frames 50000 --eval-steps 10000
        --methods maxconddiv --set progress_every=0)
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --set terminal_as_truncation=true --out results/ablations/mountaincar-truncation
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --set reward_norm=std --out results/ablations/mountaincar-reward-std
