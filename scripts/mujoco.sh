#!/usr/bin/env bash
# MuJoCo (Hopper, HalfCheetah, Ant): PPO on MaxCondDiv's reward alone against
# the random policy with the same budget, seeds 0-2. The paper trains 1,000,000
# frames; this 2-core CPU machine ran PPO at 445-566 frames/s alone and
# 165-242 frames/s with two sweeps side by side, so the budget here is
# FRAMES (default 32,000: 8 PPO batches of 4 envs x 1,000 steps; the committed
# results/mujoco-250k used FRAMES=250000, ~2 h of both cores).
# Writes $OUT/<env>-<method>-seed<S>/ (OUT defaults to results/mujoco; full
# checkpoints and all policies but the final one removed) and
# $OUT/summary.{json,md}.
# Finished runs are skipped, so a second call completes an interrupted sweep.
#   bash scripts/mujoco.sh            # or: FRAMES=16000 bash scripts/mujoco.sh
#   FRAMES=250000 OUT=results/mujoco-250k bash scripts/mujoco.sh
# STREAM=ppo or STREAM=random runs only that method, SEEDS="1 2" only those
# seeds, ENVS="halfcheetah ant" only those envs (sweeps side by side; never two
# on the same runs); EXTRA="--set normalize_advantage=true" is passed to the
# PPO runs' `train` (e.g. with OUT=results/mujoco-normadv-80k). The PPO is
# the one the committed sweeps used, PPO_OPTS (default "--set
# variant=tanh_normal --set num_envs=4"); PPO_OPTS="" gives PPOConfig's
# default, the paper's PPO.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-results/mujoco}
frames=${FRAMES:-32000}
stream=${STREAM:-all}
seeds=${SEEDS:-0 1 2}
envs=${ENVS:-hopper halfcheetah ant}
extra="${PPO_OPTS---set variant=tanh_normal --set num_envs=4} ${EXTRA:-}"
mkdir -p "$out"
for seed in $seeds; do
  for env in $envs; do
    for method in maxconddiv random; do
      [[ "$stream" == all || "$stream" == ppo && "$method" == maxconddiv \
         || "$stream" == random && "$method" == random ]] || continue
      run="$out/$env-$method-seed$seed"
      [[ -f "$run/metrics.json" ]] && continue
      rm -rf "$run"
      opts=""
      [[ "$method" == maxconddiv ]] && opts=$extra
      # shellcheck disable=SC2086
      python -m torchrl_maxconddiv.cli train --env "$env" --method "$method" \
        --frames "$frames" --seed "$seed" --out "$run" --quiet $opts
      # keep only the final policy (~0.3 MB; none for random), for `evaluate`
      if [[ -d "$run/checkpoints" ]]; then
        rm -f "$run"/checkpoints/frames_*.pt
        find "$run/checkpoints" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
      fi
    done
  done
done
if [[ "$stream" == all ]]; then
  python scripts/summarize.py "$out" "FRAMES=$frames OUT=$out bash scripts/mujoco.sh" \
    --note "PPO (Table 3) vs uniform random actions, $frames frames per run (the paper: 1,000,000), 10,000-step evaluation."
  for env in $envs; do
    python scripts/compare_figures.py "$out" "$env" --seed 0
  done
fi
