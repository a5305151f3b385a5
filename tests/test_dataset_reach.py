"""``scripts/dataset_reach.py``: what a grid-world dataset reaches."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_maxconddiv.envs.maze import GOAL
from torchrl_maxconddiv.offline.dataset import write_dataset

_PATH = Path(__file__).parents[1] / "scripts" / "dataset_reach.py"
_spec = importlib.util.spec_from_file_location("dataset_reach", _PATH)
reach_script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reach_script)


def _walk(cells):
    """Rows of one partial episode through ``cells`` (one per step)."""
    obs = torch.tensor(cells, dtype=torch.float32)
    n = len(cells) - 1
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": torch.nn.functional.one_hot(torch.zeros(n, dtype=torch.long), 4),
            "episode": torch.zeros(n, dtype=torch.long),
            "step": torch.arange(n),
            "next": {
                "observation": obs[1:],
                "reward": torch.zeros(n, 1),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_a_dataset_reports_its_cells_and_its_closest_approach(tmp_path):
    cells = [(3, 3), (3, 2), (2, 2), (2, 1), (2, 2), (1, 2)]
    folder = tmp_path / "t4" / "open_grid" / "maxconddiv+split=newest-seed3" / "dataset"
    write_dataset(
        folder, _walk(cells), {"env": "open_grid", "method": "maxconddiv", "seed": 3}
    )
    out = reach_script.main(
        [str(tmp_path / "t4"), "--env", "open_grid", "--out", str(tmp_path / "o")]
    )
    (row,) = out["datasets"]
    # next observations only: the first cell (3, 3), the closest, is not reached
    reached = set(cells[1:])
    assert row["distinct_cells"] == len(reached) == 4
    manhattan = [abs(r - GOAL[0]) + abs(c - GOAL[1]) for r, c in reached]
    assert row["fewest_moves_to_goal"] == min(manhattan) == 33
    assert row["method"] == "maxconddiv:split=newest" and row["seed"] == 3
    assert row["transitions"] == len(cells) - 1
    assert out["start_moves_to_goal"] == 38 and out["free_cells"] == 400
    saved = json.loads((tmp_path / "o" / "open_grid_reach.json").read_text())
    assert saved == out
