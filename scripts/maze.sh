#!/usr/bin/env bash
# Maze (Section 4.2): Q-learning on MaxCondDiv's reward alone against the random
# policy with the same budget, seeds 0-2, 50,000 frames (the paper trains 100
# episodes, about 50,000 steps; 4 envs x 12,500 steps here), and an evaluation of 50,000 steps
# (the paper records 50,000 steps, reset to the start every 1,000).
# Three groups:
#   maxconddiv          the default DQN (an MLP on the scaled (row, col))
#   maxconddiv-tabular  q_input=cell_onehot: a table of Q-values, one row per cell
#   random              uniform random actions
# Writes results/maze/<group>-seed<S>/ (checkpoints removed but the final
# policy), results/maze/summary.{json,md} and the side-by-side figures.
# Finished runs are skipped, so a second call completes an interrupted sweep.
# SEEDS="1" and RUNS="maxconddiv random" restrict it (sweeps side by side;
# never two on the same runs); the summary and figures cover every finished run.
#   bash scripts/maze.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/maze
mkdir -p "$out"
declare -A opts=(
  [maxconddiv]="--method maxconddiv"
  [maxconddiv-tabular]="--method maxconddiv --set q_input=cell_onehot"
  [random]="--method random"
)
for seed in ${SEEDS:-0 1 2}; do
  for group in ${RUNS:-maxconddiv maxconddiv-tabular random}; do
    run="$out/$group-seed$seed"
    [[ -f "$run/metrics.json" ]] && continue
    rm -rf "$run"
    # shellcheck disable=SC2086
    python -m torchrl_maxconddiv.cli train --env maze ${opts[$group]} \
      --frames 50000 --eval-steps 50000 --seed "$seed" --out "$run" --quiet
    # keep only the final policy (none for random), for `maxconddiv evaluate`
    if [[ -d "$run/checkpoints" ]]; then
      rm -f "$run"/checkpoints/frames_*.pt
      find "$run/checkpoints" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
    fi
  done
done
python scripts/summarize.py "$out" "bash scripts/maze.sh" \
  --note "DQN (gamma 0.9) on MaxCondDiv's reward vs uniform random actions, 50,000 frames, 50,000-step evaluation (epsilon-greedy at 0.05), maze grid of docs/evaluation.md."
python scripts/compare_figures.py "$out" maze --seed 0
