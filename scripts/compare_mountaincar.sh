#!/usr/bin/env bash
# Every exploration reward on MountainCar (Section 4.2): DQN (gamma 0.9) on each
# intrinsic reward and the random baseline, seeds 0-2, 50,000 frames,
# 10,000-step evaluation (as scripts/mountaincar_default.sh), in two halves
# side by side (scripts/compare_halves.sh). The committed results ran
#   FIRST="maxconddiv random re3" SECOND="rise icm rnd" bash scripts/compare_mountaincar.sh
# (the exact-window methods maxjdiv, kl, cmmd cost minutes per run at
# 2 tau = 400: run them with FIRST="maxjdiv kl" SECOND="cmmd").
exec bash "$(dirname "$0")/compare_halves.sh" mountaincar 10000
