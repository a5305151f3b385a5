#!/usr/bin/env bash
# Issue 13 section 2 on MountainCar: MaxCondDiv's DQN with the window split
# "overlap" (former = the oldest n - 1, current = all n) and "newest" (current =
# the newest transition alone), each at seeds 0-2, 50,000 frames, a 10,000-step
# evaluation, as results/compare/mountaincar's maxconddiv row ("halves").
# Both splits run on the O(tau d) CPU kernel (since commit f5a09a3; before it
# they ran the exact O(tau^2 d) estimator, ~200 frames/s here).
# Writes results/ablations/mountaincar-split-{overlap,newest}/.
set -euo pipefail
cd "$(dirname "$0")/.."
common=(--env mountaincar --seeds 0 1 2 --frames 50000 --eval-steps 10000
        --methods maxconddiv --set progress_every=0)
for split in newest overlap; do
  python -m torchrl_maxconddiv.cli compare "${common[@]}" \
    --set split=$split --out results/ablations/mountaincar-split-$split
done
