#!/usr/bin/env bash
# One `maxconddiv compare` of every reward on ENV, in two halves side by side
# (one core each), then one call over both halves that reads every finished run
# and writes the summary; then only each run's final policy is kept (none for
# random), for `maxconddiv evaluate`. Rerun it to continue an interrupted
# sweep: finished runs are read, unfinished ones resume.
#   bash scripts/compare_halves.sh ENV EVAL_STEPS
# FIRST="..." SECOND="..." choose the two halves' methods; ALL="..." the
# methods of the summary (default: both halves; name every finished method to
# keep earlier sweeps in it); FRAMES (default 50000) and SEEDS (default
# "0 1 2") the budget; SET="k=v ..." more options of every run (--set).
# Writes results/compare/ENV/ (OUT: another folder).
set -euo pipefail
cd "$(dirname "$0")/.."
env_name=$1
eval_steps=$2
out=${OUT:-results/compare/$env_name}
read -r -a seeds <<< "${SEEDS:-0 1 2}"
read -r -a sets <<< "${SET:-}"
common=(--env "$env_name" --seeds "${seeds[@]}" --frames "${FRAMES:-50000}"
        --eval-steps "$eval_steps" --set progress_every=0 "${sets[@]/#/--set=}"
        --out "$out")
read -r -a first <<< "${FIRST:-maxconddiv random maxjdiv kl cmmd}"
read -r -a second <<< "${SECOND:-re3 rise icm rnd}"
read -r -a all <<< "${ALL:-${first[*]} ${second[*]}}"
mkdir -p "$out"
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --methods "${first[@]}" > "$out.first.log" 2>&1 &
pid=$!
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --methods "${second[@]}" > "$out.second.log" 2>&1
wait "$pid"
python -m torchrl_maxconddiv.cli compare "${common[@]}" --methods "${all[@]}"
find "$out/runs" -name 'frames_*.pt' -delete
for run in "$out"/runs/*/checkpoints; do
  find "$run" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
done
