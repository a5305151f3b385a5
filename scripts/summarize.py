"""Summarises finished runs: one row per run, then mean, std and range per method.

    python scripts/summarize.py RESULTS_DIR "COMMAND" [--keys k1,k2,...]

Reads ``RESULTS_DIR/<name>-seed<S>/metrics.json`` (``<name>`` is ``<method>``
or ``<env>-<method>``) and writes ``RESULTS_DIR/summary.json`` and
``summary.md``: the command, the machine, every run's metrics and, per group,
the mean, the sample standard deviation (ddof=1) and the min and max over seeds.
Maze runs also get ``start_share``: the fraction of the final evaluation's
states (``evaluation_states.npz``) in the start cell (0, 0).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

DEFAULT_KEYS = (
    "visited_cells",
    "visited_pct",
    "entropy",
    "train_visited_cells",
    "train_seconds",
)
TASK_KEYS = {
    "mountaincar": ("flag_rate",),
    "maze": ("visited_free_cells", "coverage", "reached_goal"),
    "open_grid": ("visited_free_cells", "coverage", "reached_goal"),
    "hopper": ("forward", "backward"),
    "halfcheetah": ("forward", "backward"),
    "ant": ("xy_distance",),
}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, no GPU used"


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def fmt(value) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("command")
    parser.add_argument("--keys", default=None)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    out = Path(args.out)
    rows = []
    for run in sorted(out.glob("*-seed*")):
        if not (run / "metrics.json").exists():
            continue
        m = json.loads((run / "metrics.json").read_text())
        group, seed = run.name.rsplit("-seed", 1)
        keys = args.keys.split(",") if args.keys else DEFAULT_KEYS
        keys = (*keys, *TASK_KEYS.get(m["env"], ()))
        row = {"group": group, "env": m["env"], "method": m["method"]}
        row |= {"seed": int(seed), "frames": m["frames"]}
        row |= {k: m.get(k) for k in keys}
        states_file = run / "evaluation_states.npz"
        if m["env"] in ("maze", "open_grid") and states_file.is_file():
            # the share of evaluation states in the start cell (0, 0)
            states = np.load(states_file)["states"]
            row["start_share"] = float((np.abs(states[:, :2]).sum(1) < 0.5).mean())
        rows.append(row)
    if not rows:
        sys.exit(f"no finished runs under {out}")
    groups = {}
    for row in rows:
        groups.setdefault(row["group"], []).append(row)
    stats = {}
    for group, members in groups.items():
        stats[group] = {"seeds": [r["seed"] for r in members]}
        for key in dict.fromkeys(k for r in members for k in r):
            if key in ("group", "env", "method", "seed", "frames"):
                continue
            values = [float(r[key]) for r in members if r.get(key) is not None]
            if not values:
                continue
            std = statistics.stdev(values) if len(values) > 1 else float("nan")
            stats[group][key] = {
                "mean": statistics.fmean(values),
                "std": std,
                "min": min(values),
                "max": max(values),
            }
    summary = {
        "command": args.command,
        "machine": machine(),
        "commit": commit(),
        "note": args.note,
        "runs": rows,
        "per_group": stats,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    keys = [k for k in rows[0] if k not in ("env",)]
    keys = list(dict.fromkeys([*keys, *(k for r in rows for k in r if k != "env")]))
    lines = [
        f"Command: `{args.command}`",
        "",
        f"Machine: {summary['machine']}. Code at commit {summary['commit']}.",
        "",
    ]
    if args.note:
        lines += [args.note, ""]
    lines += ["## Runs", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows]
    lines += ["", "## Per group: mean ± std (min to max) over seeds", ""]
    metric_keys = [k for k in keys if k not in ("group", "method", "seed", "frames")]
    lines += ["| group | seeds | " + " | ".join(metric_keys) + " |"]
    lines += ["|" + "---|" * (len(metric_keys) + 2)]
    for group, s in stats.items():
        cells = []
        for k in metric_keys:
            if k in s:
                v = s[k]
                cells.append(
                    f"{v['mean']:.3g} ± {v['std']:.2g} "
                    f"({v['min']:.3g} to {v['max']:.3g})"
                )
            else:
                cells.append("")
        seeds = ",".join(map(str, s["seeds"]))
        lines.append(f"| {group} | {seeds} | " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print((out / "summary.md").read_text())


if __name__ == "__main__":
    main()
