#!/usr/bin/env bash
# Every exploration reward on MountainCar (Section 4.2; the paper's baselines that the
# package has): DQN (gamma 0.9) on each intrinsic reward and the random
# baseline, seeds 0-2, 50,000 frames, 10,000-step evaluation (as scripts/mountaincar_default.sh).
# Two halves run side by side (one core each), then one more call of the whole
# comparison reads every finished run and writes the summary. Rerun it to
# continue an interrupted sweep: finished runs are read, unfinished ones resume.
# FIRST="..." SECOND="..." choose the two halves' methods (the summary covers
# both).
#   bash scripts/compare_mountaincar.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/compare/mountaincar
common=(--env mountaincar --seeds 0 1 2 --frames 50000 --eval-steps 10000
        --set progress_every=0 --out "$out")
first=(${FIRST:-maxconddiv random maxjdiv kl cmmd})
second=(${SECOND:-re3 rise icm rnd})
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --methods "${first[@]}" > "$out.first.log" 2>&1 &
pid=$!
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --methods "${second[@]}" > "$out.second.log" 2>&1
wait "$pid"
python -m torchrl_maxconddiv.cli compare "${common[@]}" \
  --methods "${first[@]}" "${second[@]}"
# keep only each run's final policy (none for random), for `maxconddiv evaluate`
find "$out/runs" -name 'frames_*.pt' -delete
for run in "$out"/runs/*/checkpoints; do
  find "$run" -name 'policy_frames_*.pt' | sort | head -n -1 | xargs -r rm -f
done
