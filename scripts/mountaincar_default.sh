#!/usr/bin/env bash
# The README's main job at three seeds: MaxCondDiv (DQN) against the random
# policy on reward-free MountainCar, 20,000 frames each, default settings.
# Writes results/mountaincar/<method>-seed<S>/ (checkpoints removed but the
# final policy), results/mountaincar/summary.{json,md} and the side-by-side
# kernel-density and learning-curve figures of seed 0.
#   bash scripts/mountaincar_default.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/mountaincar
mkdir -p "$out"
for seed in 0 1 2; do
  for method in maxconddiv random; do
    run="$out/$method-seed$seed"
    rm -rf "$run"
    python -m torchrl_maxconddiv.cli train --env mountaincar --method "$method" \
      --frames 20000 --seed "$seed" --out "$run" --quiet
    # keep only the final policy (none for random), for `maxconddiv evaluate`
    if [[ -d "$run/checkpoints" ]]; then
      rm -f "$run"/checkpoints/frames_*.pt
      find "$run/checkpoints" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
    fi
  done
done
python scripts/summarize.py "$out" "bash scripts/mountaincar_default.sh" \
  --note "DQN (gamma 0.9) on MaxCondDiv's reward vs uniform random actions, 20,000 frames, 10,000-step evaluation (epsilon-greedy at 0.05), 12 x 11 grid of docs/evaluation.md; flag_rate: episodes reaching x >= 0.5 within 400 steps."
python scripts/compare_figures.py "$out" mountaincar --seed 0
