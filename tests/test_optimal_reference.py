"""The exact best task return of the grid worlds (Table 4's reference where
the online agent never reaches the goal) and its place in the table."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import relaxed_distances
from tensordict import TensorDict

from torchrl_maxconddiv.envs import LAYOUT_WALLS, MAZE_WALLS
from torchrl_maxconddiv.envs.maze import (
    GOAL,
    MOVES,
    START,
    path_lengths,
    shortest_path_length,
)
from torchrl_maxconddiv.offline import (
    evaluate_return,
    optimal_task_return,
    write_dataset,
)
from torchrl_maxconddiv.offline.dataset import (
    DatasetError,
    goal_transitions,
    read_metadata,
)
from torchrl_maxconddiv.offline.run import normalized
from torchrl_maxconddiv.offline.table4 import summarize_table4
from torchrl_maxconddiv.trainers import ConfigError


def _same_map(got: np.ndarray, expected: np.ndarray) -> bool:
    """``path_lengths``' map (``-1`` unreachable) equals the reference's
    (``inf`` unreachable)."""
    reachable = ~np.isinf(expected)
    return bool(
        ((got >= 0) == reachable).all()
        and (got[reachable] == expected[reachable]).all()
    )


@settings(max_examples=60, deadline=None)
@given(
    size=st.integers(2, 7),
    density=st.floats(0.0, 0.6),
    seed=st.integers(0, 2**31 - 1),
)
def test_shortest_paths_are_the_relaxed_distances(size, density, seed):
    rng = np.random.default_rng(seed)
    walls = rng.random((size, size)) < density
    free = np.argwhere(~walls)
    if len(free) < 2:
        return
    i, j = rng.choice(len(free), 2, replace=False)
    start, goal = tuple(int(v) for v in free[i]), tuple(int(v) for v in free[j])
    distances = relaxed_distances(walls, start)
    got = path_lengths(walls, start)
    assert got.dtype == np.int64 and _same_map(got, distances)
    expected = distances[goal]
    if math.isinf(expected):
        with pytest.raises(ValueError, match="cannot be reached"):
            shortest_path_length(walls, start, goal)
    else:
        assert shortest_path_length(walls, start, goal) == expected


@pytest.mark.parametrize("layout", ["maze", "loops", "open"])
def test_layouts_match_the_relaxed_distance(layout):
    walls = LAYOUT_WALLS[layout]
    assert shortest_path_length(walls) == relaxed_distances(walls, START)[GOAL]
    assert _same_map(path_lengths(walls, GOAL), relaxed_distances(walls, GOAL))


def test_walls_and_off_grid_cells_are_named():
    with pytest.raises(ValueError, match="start"):
        shortest_path_length(MAZE_WALLS, (1, 1))  # a wall
    with pytest.raises(ValueError, match="goal"):
        shortest_path_length(MAZE_WALLS, START, (20, 0))


class ToGoal:
    """The greedy descent of the test's own distance to the goal, then staying
    (a move off the grid); one-hot actions, as the env takes them."""

    def __init__(self, walls):
        self.dist = relaxed_distances(walls, GOAL)

    def __call__(self, td):
        obs = td.get("observation").round().long().tolist()
        row, col = obs
        size = self.dist.shape[0]
        best, action = self.dist[row, col], 1  # on the goal: down, off the grid
        for a, (d_row, d_col) in enumerate(MOVES):
            r, c = row + d_row, col + d_col
            if 0 <= r < size and 0 <= c < size and self.dist[r, c] < best:
                best, action = self.dist[r, c], a
        td.set("action", torch.nn.functional.one_hot(torch.tensor(action), 4))
        return td


@pytest.mark.parametrize("env", ["maze", "open_grid"])
def test_the_optimal_return_is_what_a_shortest_path_scores(env):
    layout = {"maze": "maze", "open_grid": "open"}[env]
    walls = LAYOUT_WALLS[layout]
    returns = evaluate_return(env, ToGoal(walls), 1, seed=0)
    assert returns == [optimal_task_return(env)]
    # H - L + 1: the goal is first reached at step L and held to step H
    assert optimal_task_return(env) == 1000 - relaxed_distances(walls, START)[GOAL] + 1


class Counted:
    """A policy that counts its calls."""

    def __init__(self, policy):
        self.policy, self.calls = policy, 0

    def __call__(self, td):
        self.calls += 1
        return self.policy(td)


def test_a_grid_world_runs_one_episode_of_a_policy_for_all():
    policy = Counted(ToGoal(LAYOUT_WALLS["maze"]))
    returns = evaluate_return("maze", policy, 3, seed=0)
    assert returns == [optimal_task_return("maze")] * 3
    assert policy.calls == 1000  # one episode: the others are the same


def test_other_envs_run_every_episode():
    def left(td):
        td.set("action", torch.nn.functional.one_hot(torch.tensor(0), 3))
        return td

    policy = Counted(left)
    returns = evaluate_return("mountaincar", policy, 3, seed=0)
    assert returns == [-500.0] * 3  # never at the flag: -1 for each of 500 steps
    assert policy.calls == 3 * 500


def test_no_optimal_return_off_the_grid_worlds():
    assert optimal_task_return("mountaincar") is None
    assert optimal_task_return("hopper") is None


def test_a_reference_no_better_than_random_normalises_to_nan():
    assert math.isnan(normalized(5.0, {"online": 0.0, "random": 0.0}))
    assert math.isnan(normalized(5.0, {"online": -1.0, "random": 0.0}))
    assert normalized(3.0, {"online": 4.0, "random": 1.0}) == pytest.approx(2 / 3)


def _write(path, payload):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))


def test_the_table_normalises_grid_worlds_by_the_optimal_return(tmp_path):
    rng = np.random.default_rng()
    random_score = float(rng.uniform(0, 5))
    _write(
        tmp_path / "maze" / "online" / "metrics.json",
        {"score": random_score, "random_score": random_score, "budget": "b"},
    )
    raw = rng.uniform(0, 800, size=3).tolist()
    for seed, score in enumerate(raw):
        _write(
            tmp_path / "maze" / f"rnd-seed{seed}" / "cql" / "metrics.json",
            {
                "score": score,
                "normalized_score": math.nan,
                "dataset_frames": 100,
                "steps": 10,
            },
        )
    table = summarize_table4(tmp_path, ["maze"], ["rnd"], [0, 1, 2], ["cql"])
    (row,) = table["rows"]
    optimal = 1000.0 - 138.0 + 1.0  # the maze's shortest path: 138 moves
    expected = [(s - random_score) / (optimal - random_score) for s in raw]
    assert row["optimal_score"] == optimal
    assert row["optimal_normalized_scores"] == pytest.approx(expected, rel=1e-12)
    assert row["optimal_mean"] == pytest.approx(sum(expected) / 3, rel=1e-12)
    assert row["optimal_ci_low"] <= row["optimal_mean"] <= row["optimal_ci_high"]
    assert math.isnan(row["mean"])  # the online reference equals random
    markdown = (tmp_path / "table4.md").read_text()
    assert f"{row['optimal_mean']:.3f} [" in markdown and "| 863 |" in markdown


def test_the_table_scores_every_run_by_the_online_run_there_now(tmp_path):
    """A run scored against an older reference (its ``normalized_score``) is
    normalised again from its raw score by the online run in the folder."""
    rng = np.random.default_rng()
    online, random_score = float(rng.uniform(500, 2000)), float(rng.uniform(-90, -10))
    _write(
        tmp_path / "ant" / "online" / "metrics.json",
        {"score": online, "random_score": random_score, "budget": "b"},
    )
    raw = rng.uniform(-300, 900, size=3).tolist()
    stale = {"online": online / 2, "random": random_score * 3}
    for seed, score in enumerate(raw):
        _write(
            tmp_path / "ant" / f"icm-seed{seed}" / "iql" / "metrics.json",
            {
                "score": score,
                "normalized_score": normalized(score, stale),
                "dataset_frames": 100,
                "steps": 10,
            },
        )
    (row,) = summarize_table4(tmp_path, ["ant"], ["icm"], [0, 1, 2], ["iql"])["rows"]
    expected = [(s - random_score) / (online - random_score) for s in raw]
    assert row["normalized_scores"] == pytest.approx(expected, rel=1e-12)
    assert row["mean"] == pytest.approx(sum(expected) / 3, rel=1e-12)
    assert row["online_score"] == online and row["raw_scores"] == raw


def test_a_partial_table_uses_the_finished_seeds(tmp_path, capsys):
    rng = np.random.default_rng()
    online, random_score = float(rng.uniform(-200, -100)), -500.0
    _write(
        tmp_path / "mountaincar" / "online" / "metrics.json",
        {"score": online, "random_score": random_score, "budget": "b"},
    )
    raw = {0: float(rng.uniform(-500, -100)), 2: float(rng.uniform(-500, -100))}
    for seed, score in raw.items():
        _write(
            tmp_path / "mountaincar" / f"icm-seed{seed}" / "cql" / "metrics.json",
            {
                "score": score,
                "normalized_score": normalized(
                    score, {"online": online, "random": random_score}
                ),
                "dataset_frames": 100,
                "steps": 10,
            },
        )
    (tmp_path / "mountaincar" / "icm-seed1" / "cql").mkdir(parents=True)  # running
    envs, methods = ["mountaincar", "maze"], ["icm", "rnd"]  # maze: not started
    with pytest.raises(FileNotFoundError):
        summarize_table4(tmp_path, envs, methods, [0, 1, 2], ["cql"])
    table = summarize_table4(
        tmp_path, envs, methods, [0, 1, 2], ["cql"], finished_only=True
    )
    (row,) = table["rows"]  # rnd has no finished seed, the maze no online run
    expected = [(raw[s] - random_score) / (online - random_score) for s in (0, 2)]
    assert (row["method"], row["seeds"]) == ("icm", [0, 2])
    assert row["mean"] == pytest.approx(sum(expected) / 2, rel=1e-12)
    assert table["finished_only"] is True
    markdown = (tmp_path / "table4.md").read_text()
    assert "| mountaincar | cql | icm |" in markdown and "| 0,2 |" in markdown
    assert "still running" in markdown
    assert [r["goal_transitions"] for r in table["rows"]] == [[None, None]]  # no data
    assert table["complete"] is False
    table = summarize_table4(  # the online run there, icm's seed 1 not yet
        tmp_path, ["mountaincar"], ["icm"], [0, 1, 2], ["cql"], finished_only=True
    )
    assert table["complete"] is False
    assert "still running" in (tmp_path / "table4.md").read_text()
    # every run asked for finished: the page no longer says "still running"
    table = summarize_table4(
        tmp_path, ["mountaincar"], ["icm"], [0, 2], ["cql"], finished_only=True
    )
    assert table["complete"] is True and table["finished_only"] is True
    assert "still running" not in (tmp_path / "table4.md").read_text()
    table = summarize_table4(tmp_path, ["mountaincar"], ["icm"], [0, 2], ["cql"])
    assert table["complete"] is True
    with pytest.raises(ConfigError, match="out: .* not a folder"):
        summarize_table4(tmp_path / "nothing", envs, methods, [0], finished_only=True)


def _reaching_rows(reached: np.ndarray) -> TensorDict:
    """Dataset rows whose ``reached`` steps get reward 1 and terminate."""
    n = len(reached)
    hit = torch.from_numpy(reached).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.rand(n, 2),
            "action": torch.rand(n, 4),
            "episode": torch.zeros(n, dtype=torch.int64),
            "step": torch.arange(n),
            "next": {
                "observation": torch.rand(n, 2),
                "reward": hit.float(),
                "terminated": hit,
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": hit.clone(),
            },
        },
        [n],
    )


def test_goal_transitions_count_the_goal_and_the_flag(tmp_path):
    rng = np.random.default_rng()
    reached = rng.random(40) < 0.2
    rows = _reaching_rows(reached)
    maze = rows.clone()
    maze["next", "terminated"].zero_()  # the maze never terminates
    write_dataset(tmp_path / "maze", maze, {"env": "maze"})
    car = rows.clone()
    car["next", "reward"].fill_(-1.0)  # MountainCar: -1 per step, the flag ends it
    write_dataset(tmp_path / "car", car, {"env": "mountaincar"})
    write_dataset(tmp_path / "hopper", car, {"env": "hopper"})
    assert goal_transitions(tmp_path / "maze") == int(reached.sum())
    assert goal_transitions(tmp_path / "car") == int(reached.sum())
    assert goal_transitions(tmp_path / "hopper") is None
    # the count is in metadata.json: a folder that kept it alone (a results/
    # copy) still answers, MuJoCo's without reading any data
    for name in ("maze", "car", "hopper"):
        meta = read_metadata(tmp_path / name)
        assert meta.get("goal_transitions") == (
            None if name == "hopper" else int(reached.sum())
        )
        shutil.rmtree(tmp_path / name / "data")
    assert goal_transitions(tmp_path / "maze") == int(reached.sum())
    assert goal_transitions(tmp_path / "car") == int(reached.sum())
    assert goal_transitions(tmp_path / "hopper") is None


def test_a_dataset_without_the_recorded_count_is_counted_from_its_data(tmp_path):
    """Datasets written before the count was recorded: counted in the data."""
    flag = np.random.default_rng().random(30) < 0.3
    rows = _reaching_rows(flag)
    rows["next", "reward"].fill_(-1.0)
    write_dataset(tmp_path / "car", rows, {"env": "mountaincar"})
    path = tmp_path / "car" / "metadata.json"
    meta = json.loads(path.read_text())
    del meta["goal_transitions"]
    path.write_text(json.dumps(meta))
    assert goal_transitions(tmp_path / "car") == int(flag.sum())
    shutil.rmtree(tmp_path / "car" / "data")
    with pytest.raises(DatasetError, match="missing"):
        goal_transitions(tmp_path / "car")
