#!/usr/bin/env bash
# A first check of PPO's advantage normalisation on HalfCheetah (seed 0, 48,000
# frames, 1,000-step evaluations): the same run with and without
# --set normalize_advantage=true, then scripts/ppo_trends.py on both.
# Writes results/mujoco-norm-check/ (about 10 min on this 2-core machine, both
# runs side by side). The first PPO (variant=tanh_normal, 4 envs), whose
# option this is.
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/mujoco-norm-check
mkdir -p "$out"
run() {  # run NAME [--set ...]
  local name=$1
  shift
  rm -rf "${out:?}/$name"
  python -m torchrl_maxconddiv.cli train --env halfcheetah --frames 48000 --seed 0 \
    --eval-steps 1000 --checkpoint-every 8000 --out "$out/$name" --quiet \
    --set variant=tanh_normal --set num_envs=4 "$@"
  rm -f "$out/$name"/checkpoints/frames_*.pt
  find "$out/$name/checkpoints" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
}
run halfcheetah-maxconddiv-normadv-seed0 --set normalize_advantage=true &
run halfcheetah-maxconddiv-seed0
wait
python scripts/ppo_trends.py "$out"
