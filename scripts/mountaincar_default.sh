#!/usr/bin/env bash
# The README's main job at three seeds: MaxCondDiv (DQN) against the random
# policy on reward-free MountainCar, 20,000 frames each, default settings.
# Writes results/mountaincar/<method>-seed<S>/ (checkpoints removed) and
# results/mountaincar/summary.{json,md}.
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
    rm -rf "$run/checkpoints"
  done
done
python - "$out" <<'PY'
import json, platform, os, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = []
for run in sorted(out.glob("*-seed*")):
    m = json.loads((run / "metrics.json").read_text())
    method, seed = run.name.rsplit("-seed", 1)
    rows.append({"method": method, "seed": int(seed), **{k: m.get(k) for k in (
        "visited_cells", "visited_pct", "entropy", "flag_rate", "train_seconds")}})
machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
(out / "summary.json").write_text(json.dumps({"machine": machine, "runs": rows}, indent=2))
keys = list(rows[0])
lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
lines += ["| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r.values()) + " |" for r in rows]
(out / "summary.md").write_text(
    "Command: `bash scripts/mountaincar_default.sh`\n\nMachine: " + machine + "\n\n" + "\n".join(lines) + "\n")
print((out / "summary.md").read_text())
PY
