"""How PPO's training went: first and last logged values of each run.

    python scripts/ppo_trends.py RESULTS_DIR

For every ``RESULTS_DIR/<env>-<method>-seed<S>/``, reads the CSV logs (TorchRL's
``CSVLogger``: ``logs/run/scalars/<group>/<name>.csv``, rows ``frames,value``)
and takes the mean of the first and of the last five rows of the episodes'
intrinsic return and, for PPO runs, of the clip fraction, approximate KL,
policy entropy and critic loss. Writes ``RESULTS_DIR/ppo_trends.json`` and a
markdown table ``ppo_trends.md``.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

SERIES = {
    "intrinsic_return": "episode/intrinsic_return.csv",
    "clip_fraction": "train/clip_fraction.csv",
    "kl_approx": "train/kl_approx.csv",
    "entropy": "train/entropy.csv",
    "loss_critic": "train/loss_critic.csv",
}


def ends(path: Path, k: int = 5) -> tuple[float, float] | None:
    if not path.exists():
        return None
    values = np.loadtxt(path, delimiter=",", ndmin=2)[:, 1]
    return float(values[:k].mean()), float(values[-k:].mean())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results_dir", type=Path)
    args = parser.parse_args(argv)
    rows = []
    for run in sorted(args.results_dir.iterdir()):
        if not re.search(r"-seed\d+$", run.name) or not (run / "metrics.json").exists():
            continue
        row = {"run": run.name}
        for name, rel in SERIES.items():
            pair = ends(run / "logs" / "run" / "scalars" / rel)
            if pair is not None:
                row[f"{name}_first5"], row[f"{name}_last5"] = pair
        rows.append(row)
    (args.results_dir / "ppo_trends.json").write_text(json.dumps(rows, indent=2) + "\n")
    keys = sorted({k for row in rows for k in row if k != "run"})
    lines = [
        "Command: `python scripts/ppo_trends.py " + str(args.results_dir) + "`",
        "",
        "Means of the first and of the last 5 logged values of each run.",
        "",
        "| run | " + " | ".join(keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for row in rows:
        cells = [f"{row[k]:.3g}" if k in row else "" for k in keys]
        lines.append(f"| {row['run']} | " + " | ".join(cells) + " |")
    (args.results_dir / "ppo_trends.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
