#!/usr/bin/env bash
# Every exploration reward on the maze (Section 4.2; the paper's baselines that
# the package has): DQN (gamma 0.9) on each intrinsic reward and the random
# baseline, seeds 0-2, 50,000 frames, 50,000-step evaluation (as
# scripts/maze.sh), in two halves side by side (scripts/compare_halves.sh).
#   bash scripts/compare_maze.sh
exec bash "$(dirname "$0")/compare_halves.sh" maze 50000
