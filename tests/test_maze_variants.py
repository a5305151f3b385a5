"""Issue 13, section 5 (the maze): the maze with loops, tabular Q-learning
(``optimizer="sgd"``), and the frame-stacked Q-network (``frame_stack``)."""

from __future__ import annotations

import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_trainers import assert_same_runs, run_killed_and_resumed, tiny_dqn
from torchrl.objectives import SoftUpdate

from torchrl_maxconddiv.envs import ENV_FACTS, make_env, paper_ccsd
from torchrl_maxconddiv.envs.maze import (
    LAYOUT_WALLS,
    MAZE_LOOPS_REMOVED,
    MAZE_LOOPS_WALLS,
    MAZE_SIZE,
    MAZE_WALLS,
    MazeEnv,
    make_loop_walls,
    make_maze_walls,
)
from torchrl_maxconddiv.evaluation import evaluate_episodes
from torchrl_maxconddiv.trainers import ConfigError, DQNConfig, RunFolder, train
from torchrl_maxconddiv.trainers.dqn import (
    build_dqn,
    fast_dqn_steps,
    make_dqn_optimizer,
    reference_dqn_steps,
)
from torchrl_maxconddiv.trainers.evaluate import evaluate_policy
from torchrl_maxconddiv.trainers.run_folder import load_checkpoint
from torchrl_maxconddiv.trainers.train_env import (
    make_eval_env,
    make_train_env,
    policy_in_key,
)


# ----------------------------------------------------------- maze with loops
def free_graph(walls: np.ndarray) -> tuple[set, set]:
    """Free cells and the undirected edges between 4-neighbouring free cells."""
    cells = {tuple(c) for c in np.argwhere(~walls).tolist()}
    edges = {
        (c, (c[0] + dr, c[1] + dc))
        for c in cells
        for dr, dc in ((1, 0), (0, 1))
        if (c[0] + dr, c[1] + dc) in cells
    }
    return cells, edges


def reachable(walls: np.ndarray, start=(0, 0)) -> set:
    cells, edges = free_graph(walls)
    neighbours = {c: [] for c in cells}
    for a, b in edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    seen, queue = {start}, deque([start])
    while queue:
        for n in neighbours[queue.popleft()]:
            if n not in seen:
                seen.add(n)
                queue.append(n)
    return seen


class TestMazeLoops:
    def test_connected_with_cycles(self):
        cells, edges = free_graph(MAZE_LOOPS_WALLS)
        assert reachable(MAZE_LOOPS_WALLS) == cells  # connected
        # each removed wall adds a cell and two edges: one cycle each
        assert len(edges) == len(cells) - 1 + MAZE_LOOPS_REMOVED
        maze_cells, maze_edges = free_graph(MAZE_WALLS)
        assert len(maze_edges) == len(maze_cells) - 1  # the control: a tree
        assert len(cells) == len(maze_cells) + MAZE_LOOPS_REMOVED == 221

    def test_distances_of_the_docs(self):
        """docs/envs.md: the goal 42 steps away (138 in the maze), no free
        cell farther."""
        from tests.test_envs import bfs_distances

        dist = bfs_distances(MAZE_LOOPS_WALLS)
        assert dist[(19, 19)] == 42
        assert max(dist.values()) == 42

    def test_removed_walls(self):
        removed = np.argwhere(MAZE_WALLS & ~MAZE_LOOPS_WALLS)
        assert len(removed) == MAZE_LOOPS_REMOVED == 20
        assert not (MAZE_LOOPS_WALLS & ~MAZE_WALLS).any()  # no wall added
        for row, col in removed.tolist():  # each between two rooms of the core
            assert (row + col) % 2 == 1 and max(row, col) < MAZE_SIZE - 1
        assert not MAZE_LOOPS_WALLS.flags.writeable

    def test_deterministic_and_pinned(self):
        assert np.array_equal(make_loop_walls(make_maze_walls()), MAZE_LOOPS_WALLS)
        other = make_loop_walls(MAZE_WALLS, seed=2)
        assert not np.array_equal(other, MAZE_LOOPS_WALLS)
        assert int((~other).sum()) == 221
        # the layout of results/compare/maze-loops (docs/results.md)
        assert np.argwhere(MAZE_WALLS & ~MAZE_LOOPS_WALLS).tolist() == [
            [0, 3], [4, 15], [7, 6], [7, 8], [8, 17], [9, 2], [9, 6], [9, 8],
            [10, 7], [11, 10], [11, 12], [12, 3], [12, 11], [13, 6], [13, 14],
            [14, 1], [14, 15], [14, 17], [17, 2], [17, 16],
        ]  # fmt: skip
        assert np.array_equal(make_loop_walls(MAZE_WALLS, removed=0), MAZE_WALLS)

    @pytest.mark.parametrize("removed", [-1, 82])
    def test_bad_removed(self, removed):
        with pytest.raises(ValueError, match=r"removed must be in \[0, 81\]"):
            make_loop_walls(MAZE_WALLS, removed)

    def test_env_walks_through_a_removed_wall(self):
        env = gym.make("MaxCondDiv/MazeLoops-v0")
        assert env.spec.max_episode_steps == 1000
        assert env.unwrapped.walls is LAYOUT_WALLS["loops"] is MAZE_LOOPS_WALLS
        env.reset(seed=0)
        for action in (3, 3, 3):  # right along row 0: (0, 3) was a wall
            obs, *_ = env.step(action)
        np.testing.assert_array_equal(obs, [0, 3])
        plain = MazeEnv("maze")
        plain.reset()
        for action in (3, 3, 3):
            obs, *_ = plain.step(action)
        np.testing.assert_array_equal(obs, [0, 2])

    def test_facts_sigma_tau_and_evaluation(self):
        facts = ENV_FACTS["maze_loops"]
        assert (facts.sigma, facts.window) == (0.1, 50)
        assert paper_ccsd("maze_loops") == paper_ccsd("maze") == (0.1, 25)
        assert (facts.trainer, facts.task, facts.layout) == ("dqn", "maze", "loops")
        assert facts.grid is ENV_FACTS["maze"].grid and facts.grid_cells
        transform = make_env("maze_loops").transform[-1]
        assert (transform.tau, transform.sigma) == (25, 0.1)
        positions = np.array([[0, 0], [0, 1], [0, 2], [0, 3], [0, 2]], np.float32)
        metrics = evaluate_episodes("maze_loops", [positions])
        assert metrics["free_cells"] == 221 and metrics["visited_free_cells"] == 4
        with pytest.raises(ValueError, match="inside a wall"):
            evaluate_episodes("maze", [positions])  # (0, 3) is a wall there


# ----------------------------------------------------- tabular Q-learning
GAMMA, ALPHA = 0.9, 0.3


def tabular_config(path: str, target_tau: float) -> DQNConfig:
    return DQNConfig(
        env="maze",
        num_envs=2,
        q_input="cell_onehot",
        optimizer="sgd",
        lr=ALPHA / 2,  # mse_loss's gradient is 2 (Q - y): alpha = 2 lr
        loss_function="l2",
        batch_size=1,
        updates_per_batch=60,
        max_grad_norm=0,
        target_tau=target_tau,
        gamma=GAMMA,
        update_path=path,
    )


def random_cell_transitions(n: int, gen: torch.Generator) -> TensorDict:
    """Transitions on a 3 x 3 corner of the grid (cells repeat, so one
    update's result feeds the next), rewards at the maze's scale (~100)."""
    obs = torch.randint(3, (n, 2), generator=gen).float()
    next_obs = torch.randint(3, (n, 2), generator=gen).float()
    action = torch.nn.functional.one_hot(torch.randint(4, (n,), generator=gen), 4)
    terminated = torch.rand(n, 1, generator=gen) < 0.2
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {
                "observation": next_obs,
                "reward": 100 * torch.rand(n, 1, generator=gen),
                "terminated": terminated,
                "done": terminated,
            },
        },
        batch_size=[n],
    )


class InOrder:
    """A stand-in replay buffer: ``sample(k)`` gives the next ``k`` transitions."""

    def __init__(self, batch: TensorDict) -> None:
        self.batch, self.at = batch, 0

    def sample(self, k: int) -> TensorDict:
        out = self.batch[self.at : self.at + k]
        self.at += k
        return out


@pytest.fixture(scope="module")
def maze_env():
    env = make_train_env(DQNConfig(env="maze", num_envs=2))
    yield env
    env.close()


@pytest.mark.parametrize("target_tau", [1.0, 0.3])
@pytest.mark.parametrize("path", ["fast", "reference"])
def test_sgd_on_the_cell_table_is_tabular_q_learning(maze_env, path, target_tau):
    config = tabular_config(path, target_tau)
    torch.manual_seed(0)
    with warnings.catch_warnings():  # SoftUpdate warns for tau > 0.5
        warnings.simplefilter("ignore", UserWarning)
        algorithm = build_dqn(config, maze_env)
        updater = SoftUpdate(loss_module_of(algorithm), tau=target_tau)
    loss_module = algorithm.state["loss"]
    weight = algorithm.policy[0][0].module[1].weight  # [4 actions, 400 cells]
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():  # start from random tables, target apart from online
        weight.copy_(50 * torch.rand(weight.shape, generator=gen))
        (target,) = loss_module.target_value_network_params.values(True, True)
        target.copy_(50 * torch.rand(target.shape, generator=gen))
    q = weight.detach().double().T.clone()  # Q[cell, action], float64
    q_target = target.detach().double().T.clone()
    batch = random_cell_transitions(config.updates_per_batch, gen)

    steps = (fast_dqn_steps if path == "fast" else reference_dqn_steps)(
        config,
        algorithm.policy[0],
        loss_module,
        updater,
        make_dqn_optimizer(config, loss_module.parameters(), fused=path == "fast"),
    )
    steps(InOrder(batch))

    # Watkins' Q-learning, one transition at a time, in float64.
    cell = lambda p: int(p[0]) * MAZE_SIZE + int(p[1])  # noqa: E731
    for i in range(config.updates_per_batch):
        s, s2 = cell(batch["observation"][i]), cell(batch["next", "observation"][i])
        a = int(batch["action"][i].argmax())
        r = float(batch["next", "reward"][i])
        alive = 0.0 if bool(batch["next", "terminated"][i]) else 1.0
        y = r + GAMMA * alive * q_target[s2].max()
        q[s, a] += ALPHA * (y - q[s, a])
        q_target = (1 - target_tau) * q_target + target_tau * q
    torch.testing.assert_close(weight.detach().double().T, q, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(target.double().T, q_target, rtol=1e-5, atol=1e-4)
    assert (q - 50).abs().max() > 10  # the table moved far from its start


def loss_module_of(algorithm):
    return algorithm.state["loss"]


# --------------------------------------------------------- frame stacking
def expected_stack(frames: list[torch.Tensor], k: int) -> torch.Tensor:
    """The last ``k`` frames of an episode, oldest first; before the episode
    had ``k``, its first frame repeated."""
    window = [frames[0]] * max(0, k - len(frames)) + frames[-k:]
    return torch.cat(window, -1)


def test_frame_stack_in_the_train_env_with_partial_resets():
    k = 3
    env = make_train_env(DQNConfig(env="maze", num_envs=2, frame_stack=k))
    assert policy_in_key(env) == "observation_stack"
    assert env.observation_spec["observation_stack"].shape == (2, 2 * k)
    td = env.reset()
    episodes = [[td["observation_norm"][i]] for i in range(2)]
    gen = torch.Generator().manual_seed(0)
    for t in range(12):
        td["action"] = torch.nn.functional.one_hot(
            torch.randint(4, (2,), generator=gen), 4
        )
        td = env.step(td)["next"].clone()
        for i in range(2):
            episodes[i].append(td["observation_norm"][i])
        if t == 6:  # reset sub-env 0 alone
            td["_reset"] = torch.tensor([[True], [False]])
            td = env.reset(td)  # (as the collector does: sub-env 1 carried over)
            episodes[0] = [td["observation_norm"][0]]
        for i in range(2):
            torch.testing.assert_close(
                td["observation_stack"][i], expected_stack(episodes[i], k)
            )
    assert len(episodes[1]) == 13 and len(episodes[0]) == 6
    assert any(not torch.equal(f, episodes[1][0]) for f in episodes[1])  # it moved
    env.close()


def test_frame_stack_in_the_eval_env():
    config = DQNConfig(env="maze", frame_stack=4, eval_steps=40)
    env = make_eval_env(config, 0)
    rollout = env.rollout(10, break_when_any_done=False)
    frames = [rollout["observation_norm"][0]]
    for t in range(10):
        frames.append(rollout["next", "observation_norm"][t])
        torch.testing.assert_close(
            rollout["next", "observation_stack"][t], expected_stack(frames, 4)
        )
    env.close()


def test_frame_stack_resume_is_identical(tmp_path):
    # A frame stack across the kill: the carried observation and the
    # transform's buffer both come back from the checkpoint.
    config = tiny_dqn(frame_stack=3)
    train(config, tmp_path / "whole")
    run_killed_and_resumed(config, tmp_path / "resumed", kill_after=4)
    assert_same_runs(
        tmp_path / "whole", tmp_path / "resumed", ("policy", "loss", "optimizer")
    )
    state = load_checkpoint(RunFolder(tmp_path / "whole").latest_checkpoint())
    weight = state["policy"]["module.0.module.0.module.0.weight"]
    assert weight.shape[-1] == 2 * 3  # the Q-network reads the stack
    env_state = state["collector"]["collector"]["env_state_dict"]
    (buffer,) = [
        v for k, v in env_state.items() if k.endswith("_cat_buffers_observation_norm")
    ]
    assert buffer.shape == (2, 6)


def test_frame_stack_policy_runs_in_evaluation():
    config = DQNConfig(env="maze", num_envs=2, frame_stack=2, eval_steps=30)
    algorithm = build_dqn(config, make_train_env(config))
    metrics, episodes = evaluate_policy(config, algorithm.policy, 30)
    assert sum(len(e) for e in episodes) == 31 and metrics["visited_cells"] >= 1


@pytest.mark.parametrize(
    "options, field",
    [
        (dict(optimizer="rmsprop"), "optimizer"),
        (dict(frame_stack=0), "frame_stack"),
        (dict(frame_stack=2.0), "frame_stack"),
        (dict(frame_stack=2, q_input="cell_onehot"), "frame_stack"),
        (dict(max_grad_norm=-1.0), "max_grad_norm"),
    ],
)
def test_bad_options_name_their_field(options, field):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        DQNConfig(env="maze", **options).check()
