"""Exploration metrics on hand-made trajectories, and the rollout glue."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_maxconddiv.envs import MAZE_WALLS, make_env
from torchrl_maxconddiv.evaluation import (
    EVAL_GRIDS,
    Grid,
    cell_entropy,
    cell_indices,
    cumulative_visited,
    episodes_from_rollout,
    evaluate_episodes,
    exploration_metrics,
    kde_grid,
    maze_coverage,
    mountaincar_flag_rate,
    rollout_episodes,
    visited_cells,
    visited_pct,
    x_displacement,
    xy_distance,
)

LINE = Grid(dims=(0,), lows=(0.0,), highs=(4.0,), bins=(4,))  # cells of width 1


def entropy_of(counts):
    p = np.asarray(counts, dtype=float) / sum(counts)
    return float(-(p * np.log(p)).sum())


class TestGrid:
    def test_edges_and_cells(self):
        np.testing.assert_allclose(LINE.edges()[0], [1.0, 2.0, 3.0])
        assert LINE.n_cells == 4
        assert EVAL_GRIDS["mountaincar"].n_cells == 132
        assert EVAL_GRIDS["halfcheetah"].n_cells == 300

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(dims=(0, 1), lows=(0.0,), highs=(1.0,), bins=(2,)), "one length"),
            (dict(dims=(0, 0), lows=(0, 0), highs=(1, 1), bins=(2, 2)), "distinct"),
            (dict(dims=(0,), lows=(1.0,), highs=(1.0,), bins=(2,)), "lows < highs"),
            (dict(dims=(0,), lows=(0.0,), highs=(1.0,), bins=(0,)), "bins"),
            (dict(dims=(0,), lows=(0.0,), highs=(math.inf,), bins=(2,)), "finite"),
        ],
    )
    def test_bad_grids(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            Grid(**kwargs)


class TestCellIndices:
    def test_bins_edges_and_clamping(self):
        states = np.array([[0.5], [1.0], [2.99], [3.0], [-5.0], [100.0]])
        # an edge value belongs to the upper cell; out-of-range values clamp
        np.testing.assert_array_equal(
            cell_indices(states, LINE)[:, 0], [0, 1, 2, 3, 0, 3]
        )

    def test_picks_the_grid_dims(self):
        grid = Grid(dims=(2, 0), lows=(0, 0), highs=(2, 10), bins=(2, 5))
        states = np.array([[9.0, -7.0, 0.5], [1.0, 3.0, 1.5]])
        np.testing.assert_array_equal(cell_indices(states, grid), [[0, 4], [1, 0]])

    def test_maze_grid_is_one_cell_per_position(self):
        positions = np.array([(r, c) for r in range(20) for c in range(20)], float)
        cells = cell_indices(positions, EVAL_GRIDS["maze"])
        np.testing.assert_array_equal(cells, positions.astype(int))
        assert visited_cells(positions, EVAL_GRIDS["maze"]) == 400

    def test_bad_states(self):
        with pytest.raises(ValueError, match="NaN"):
            cell_indices(np.array([[0.5], [np.nan]]), LINE)
        with pytest.raises(ValueError, match=r"\[T, D\]"):
            cell_indices(np.array([0.5, 1.5]), LINE)
        with pytest.raises(ValueError, match="dimensions"):
            cell_indices(np.ones((3, 2)), EVAL_GRIDS["hopper"])


class TestCountsAndEntropy:
    def test_three_and_one(self):
        states = np.array([[0.5], [0.7], [3.2], [0.1]])  # counts 3 and 1
        assert visited_cells(states, LINE) == 2
        assert visited_pct(states, LINE) == 50.0
        expected = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
        assert cell_entropy(states, LINE) == pytest.approx(expected, abs=1e-12)
        assert exploration_metrics(states, LINE) == {
            "visited_cells": 2,
            "visited_pct": 50.0,
            "entropy": pytest.approx(expected, abs=1e-12),
            "n_cells": 4,
        }

    def test_two_dimensional_counts(self):
        grid = EVAL_GRIDS["mountaincar"]  # cells 0.15 wide in x, 0.0127 in v
        states = np.array(
            [
                [-0.5, 0.0],
                [-0.49, 0.001],  # same cell as the first
                [-0.5, 0.03],  # another v cell
                [0.55, 0.0],  # another x cell
                [0.55, 0.0],
                [0.55, 0.0],
            ]
        )
        assert visited_cells(states, grid) == 3
        assert cell_entropy(states, grid) == pytest.approx(entropy_of([2, 1, 3]))
        assert visited_pct(states, grid) == pytest.approx(100 * 3 / 132)

    def test_uniform_and_single_cell(self):
        uniform = np.array([[0.5], [1.5], [2.5], [3.5]] * 5)
        assert cell_entropy(uniform, LINE) == pytest.approx(math.log(4))
        assert cell_entropy(np.full((7, 1), 2.2), LINE) == 0.0
        with pytest.raises(ValueError, match="no states"):
            cell_entropy(np.zeros((0, 1)), LINE)

    def test_cumulative_curve_by_hand(self):
        states = np.array([[0.5], [0.6], [1.5], [0.2], [3.9], [1.1], [2.0]])
        np.testing.assert_array_equal(
            cumulative_visited(states, LINE), [1, 1, 2, 2, 3, 3, 4]
        )

    def test_cumulative_curve_on_random_walk(self):
        rng = np.random.default_rng(0)
        states = np.cumsum(rng.normal(size=(500, 2)), axis=0)
        grid = Grid((0, 1), (-20, -20), (20, 20), (10, 10))
        curve = cumulative_visited(states, grid)
        assert curve.shape == (500,) and curve[0] == 1
        assert (np.diff(curve) >= 0).all()
        assert curve[-1] == visited_cells(states, grid) > 5


class TestTaskSignals:
    def test_flag_rate(self):
        reached = np.array([-0.5, 0.1, 0.5])  # exactly the threshold counts
        missed = np.array([-0.5, 0.2, 0.49])
        assert mountaincar_flag_rate([reached, missed, missed]) == pytest.approx(1 / 3)
        assert mountaincar_flag_rate([reached], threshold=0.51) == 0.0
        late = np.concatenate([np.full(401, -0.5), [0.55]])  # at step 401
        assert mountaincar_flag_rate([late]) == 0.0
        assert mountaincar_flag_rate([late], within=401) == 1.0
        with pytest.raises(ValueError, match="no episodes"):
            mountaincar_flag_rate([])

    def test_maze_coverage(self):
        path = np.array([[0, 0], [0, 1], [0, 2], [0, 1]], float)
        out = maze_coverage(path)
        assert out == {
            "free_cells": 201,
            "visited_free_cells": 3,
            "coverage": pytest.approx(3 / 201),
            "reached_goal": False,
        }
        end = np.array([[18, 18], [19, 18], [19, 19]], float)
        assert maze_coverage(end)["reached_goal"]
        with pytest.raises(ValueError, match="wall"):
            maze_coverage(np.array([[1.0, 0.0]]))  # (1, 0) is a wall
        with pytest.raises(ValueError, match="outside"):
            maze_coverage(np.array([[20.0, 0.0]]))

    def test_x_displacement(self):
        forward = np.array([[1.0, 9], [2.0, 9], [3.5, 9], [3.0, 9]])
        backward = np.array([[0.0, 9], [-1.0, 9], [-0.5, 9]])
        out = x_displacement([forward, backward])
        assert out == {"forward": 2.5, "backward": -1.0}
        assert x_displacement([forward], dim=1) == {"forward": 0.0, "backward": 0.0}

    def test_xy_distance(self):
        episode = np.array([[1.0, 1.0, 7.0], [2.0, 2.0, 7.0], [4.0, 5.0, 7.0]])
        assert xy_distance([episode]) == pytest.approx(5.0)  # a 3-4-5 triangle
        assert xy_distance([episode], dims=(0, 2)) == pytest.approx(3.0)

    def test_evaluate_episodes(self):
        episodes = [
            np.array([[-0.5, 0.0], [-0.2, 0.03], [0.5, 0.04]]),  # reaches the flag
            np.array([[-0.5, 0.0], [-0.55, -0.01]]),
        ]
        out = evaluate_episodes("mountaincar", episodes)
        assert out["flag_rate"] == 0.5
        assert out["visited_cells"] == visited_cells(
            np.concatenate(episodes), EVAL_GRIDS["mountaincar"]
        )
        assert out["visited_cells"] == 4
        maze = evaluate_episodes("maze", [np.array([[0, 0], [0, 1.0]])])
        assert maze["visited_free_cells"] == 2 and maze["visited_cells"] == 2
        grid = evaluate_episodes("open_grid", [np.array([[1.0, 0.0]])])
        assert grid["free_cells"] == 400
        with pytest.raises(ValueError, match="valid names"):
            evaluate_episodes("thought", episodes)


class TestEvalGridIndices:
    """The MuJoCo grids' dims point at root x, its velocity, and Ant's x-y."""

    @pytest.mark.parametrize(
        "name, env_id, qpos, qvel",
        [
            ("hopper", "MaxCondDiv/Hopper-v0", [0], [0]),
            ("halfcheetah", "MaxCondDiv/HalfCheetah-v0", [0], [0]),
            ("ant", "MaxCondDiv/Ant-v0", [0, 1], []),
        ],
    )
    def test_indices(self, name, env_id, qpos, qvel):
        env = gym.make(env_id)
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(30):
            obs = env.step(env.action_space.sample())[0]
        data = env.unwrapped.data
        dims = EVAL_GRIDS[name].dims
        expected = [data.qpos[i] for i in qpos] + [data.qvel[i] for i in qvel]
        np.testing.assert_allclose(obs[list(dims)], expected)
        assert np.abs(expected).min() > 1e-4  # compared with something moving


class TestRolloutGlue:
    def test_episodes_from_rollout_by_hand(self):
        obs = torch.tensor([[0.0], [1.0], [9.0], [10.0], [11.0]])
        nxt = torch.tensor([[1.0], [2.0], [10.0], [11.0], [12.0]])
        done = torch.tensor([False, True, False, False, False]).unsqueeze(-1)
        td = TensorDict(
            {"observation": obs, "next": {"observation": nxt, "done": done}},
            batch_size=[5],
        )
        episodes = episodes_from_rollout(td)
        assert [e[:, 0].tolist() for e in episodes] == [
            [0.0, 1.0, 2.0],  # the terminal state 2 is kept
            [9.0, 10.0, 11.0, 12.0],  # unfinished
        ]
        batched = torch.stack([td, td])  # [2, 5]
        assert len(episodes_from_rollout(batched)) == 4

    def test_rollout_episodes_on_the_maze(self):
        env = make_env("maze", maxconddiv=False)
        episodes = rollout_episodes(env, 1500, seed=0)
        assert [len(e) for e in episodes] == [1001, 501]  # reset after 1000 steps
        assert all((e[0] == 0).all() for e in episodes)
        states = np.concatenate(episodes)
        assert not MAZE_WALLS[states[:, 0].astype(int), states[:, 1].astype(int)].any()
        metrics = evaluate_episodes("maze", episodes)
        assert 1 < metrics["visited_free_cells"] < 201

    def test_rollout_episodes_is_reproducible(self):
        env = make_env("mountaincar", maxconddiv=False)
        torch.manual_seed(42)
        state = torch.random.get_rng_state()
        a = rollout_episodes(env, 300, seed=1)
        assert torch.equal(torch.random.get_rng_state(), state)  # RNG untouched
        b = rollout_episodes(env, 300, seed=1)
        c = rollout_episodes(env, 300, seed=2)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert not np.array_equal(a[0], c[0])
        # without a seed, two calls draw different actions
        d, e = rollout_episodes(env, 50), rollout_episodes(env, 50)
        assert not np.array_equal(d[0], e[0])


class TestKDE:
    def test_one_point_is_a_gaussian(self):
        xs, ys, d = kde_grid(np.array([[1.0, -2.0]]), (0, -4), (2, 0), (3, 5), (0.5, 2))
        assert xs.tolist() == [0, 1, 2] and ys.tolist() == [-4, -3, -2, -1, 0]
        gx = np.exp(-0.5 * ((xs - 1) / 0.5) ** 2) / (math.sqrt(2 * math.pi) * 0.5)
        gy = np.exp(-0.5 * ((ys + 2) / 2) ** 2) / (math.sqrt(2 * math.pi) * 2)
        np.testing.assert_allclose(d, np.outer(gx, gy), rtol=1e-12)
        assert d[1, 2] == d.max()

    def test_mean_of_the_points_kernels_and_mass_one(self):
        points = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 1.0]])
        args = ((-10, -10), (10, 10), (201, 201), (1.0, 1.0))
        _, _, both = kde_grid(points, *args)
        _, _, a = kde_grid(points[:1], *args)
        _, _, b = kde_grid(points[2:], *args)
        np.testing.assert_allclose(both, (2 * a + b) / 3, rtol=1e-12)
        assert abs(both.sum() * 0.1 * 0.1 - 1) < 1e-6  # a Riemann sum of the mass

    def test_scotts_bandwidth_and_its_floor(self):
        rng = np.random.default_rng(0)
        points = np.stack([rng.normal(0, 2, 64), np.full(64, 5.0)], axis=1)
        h = points[:, 0].std() * 64 ** (-1 / 6)  # Scott: std N^(-1/6) = std / 2
        _, _, auto = kde_grid(points, (-5, 0), (5, 10), (11, 11))
        _, _, given = kde_grid(points, (-5, 0), (5, 10), (11, 11), (h, 0.1))
        np.testing.assert_allclose(auto, given, rtol=1e-12)  # floor: 1 % of 10

    @pytest.mark.parametrize(
        "points, bandwidth",
        [
            (np.zeros((0, 2)), None),
            (np.zeros((3, 3)), None),
            (np.array([[np.nan, 0.0]]), None),
            (np.zeros((1, 2)), (1.0, 0.0)),
        ],
    )
    def test_bad_input_raises(self, points, bandwidth):
        with pytest.raises(ValueError):
            kde_grid(points, (0, 0), (1, 1), (4, 4), bandwidth)


def test_every_env_name_has_its_grid_and_task_in_the_registry():
    from torchrl_maxconddiv.envs import ENV_FACTS

    tasks = {"flag_rate", "maze", "open_grid", "x_displacement", "xy_distance"}
    for name, facts in ENV_FACTS.items():
        assert isinstance(facts.grid, Grid), name
        assert facts.task in tasks, name
        assert EVAL_GRIDS[name] is facts.grid
    assert set(EVAL_GRIDS) == set(ENV_FACTS)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 300), st.integers(0, 2**31 - 1))
def test_visit_counts_count_every_state_once(n, seed):
    from torchrl_maxconddiv.evaluation import visit_counts

    grid = EVAL_GRIDS["mountaincar"]
    rng = np.random.default_rng(seed)
    # states inside and outside the box (outside ones fall in edge cells)
    states = rng.uniform([-1.5, -0.1], [0.9, 0.1], size=(n, 2))
    counts = visit_counts(states, grid)
    assert counts.shape == grid.bins and counts.sum() == n
    assert (counts > 0).sum() == visited_cells(states, grid)
    # each state's cell, counted by hand
    expected = np.zeros(grid.bins, dtype=np.int64)
    for x, v in states:
        i = min(max(int(np.floor((x + 1.2) / 1.8 * 12)), 0), 11)
        j = min(max(int(np.floor((v + 0.07) / 0.14 * 11)), 0), 10)
        expected[i, j] += 1
    np.testing.assert_array_equal(counts, expected)
