"""How far each grid-world dataset of a Table 4 run gets toward the goal.

    python scripts/dataset_reach.py TABLE4_DIR [--env maze] [--out results/table4]

For every ``TABLE4_DIR/<env>/<method>-seed<S>/dataset`` (``maxconddiv
table4``'s layout), reads the transitions back (checked against their
metadata) and writes, per dataset: its transitions and episodes, the distinct
cells its next observations reach, and the fewest moves from any of those
cells to the goal (0: the goal is in the data), with the start's own distance
beside it. Writes ``<out>/<env>_reach.{json,md}``. An offline learner cannot
learn a goal its data never reaches; this says how close each explorer came.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_maxconddiv.envs.factory import ENV_FACTS
from torchrl_maxconddiv.envs.maze import GOAL, LAYOUT_WALLS, START, path_lengths
from torchrl_maxconddiv.offline.dataset import load_transitions, read_metadata

#: The grid worlds (a maze layout each).
GRID_ENVS = sorted(name for name, facts in ENV_FACTS.items() if facts.layout)


def reach(dataset: Path, distance: np.ndarray) -> dict:
    """The facts of one dataset folder (see the module's docstring)."""
    meta = read_metadata(dataset)
    rows = load_transitions(dataset)
    cells = rows.get(("next", "observation")).numpy().round().astype(np.int64)
    cells = np.unique(cells.reshape(-1, 2), axis=0)
    to_goal = distance[cells[:, 0], cells[:, 1]]
    if (to_goal < 0).any():
        raise ValueError(f"{dataset}: an observation lies on a wall of the layout.")
    label = dataset.parent.name.rsplit("-seed", 1)[0].replace("+", ":")
    return {
        "method": label,
        "seed": meta["seed"],
        "transitions": int(rows.shape[0]),
        "episodes": int(meta.get("episodes", -1)),
        "distinct_cells": int(cells.shape[0]),
        "fewest_moves_to_goal": int(to_goal.min()),
    }


def markdown(env: str, start_distance: int, free: int, rows: list[dict]) -> str:
    lines = [
        f"# How far each {env} dataset gets toward the goal",
        "",
        "Command: `python scripts/dataset_reach.py TABLE4_DIR --env "
        f"{env}`. Free cells: {free}; the start is {start_distance} moves "
        "from the goal.",
        "",
        "| method | seed | transitions | distinct cells | fewest moves to the goal |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['seed']} | {r['transitions']} | "
            f"{r['distinct_cells']} | {r['fewest_moves_to_goal']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table4_dir", type=Path)
    parser.add_argument("--env", default="maze", choices=GRID_ENVS)
    parser.add_argument("--out", type=Path, default=Path("results/table4"))
    args = parser.parse_args(argv)
    walls = LAYOUT_WALLS[ENV_FACTS[args.env].layout]
    distance = path_lengths(walls, GOAL)  # moves are symmetric: to the goal
    folders = sorted((args.table4_dir / args.env).glob("*-seed*/dataset"))
    if not folders:
        parser.error(f"no dataset under {args.table4_dir / args.env}")
    rows = [reach(folder, distance) for folder in folders]
    result = {
        "env": args.env,
        "free_cells": int((~walls).sum()),
        "start_moves_to_goal": int(distance[START]),
        "datasets": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.env}_reach.json").write_text(json.dumps(result, indent=2))
    text = markdown(args.env, result["start_moves_to_goal"], result["free_cells"], rows)
    (args.out / f"{args.env}_reach.md").write_text(text)
    print(text)
    return result


if __name__ == "__main__":
    main()
