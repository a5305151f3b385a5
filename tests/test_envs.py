"""The paper's environments: registration, the maze, ``make_env``."""

from __future__ import annotations

import functools
import pickle
import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from reference import window_rewards
from test_batched import log_window_rewards
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform
from torchrl_maxconddiv.envs import (
    ENV_IDS,
    ENV_NAMES,
    MAZE_WALLS,
    PAPER_CCSD,
    MazeEnv,
    make_env,
    paper_ccsd,
    register_envs,
)
from torchrl_maxconddiv.envs.maze import layout_to_text, make_maze_walls

# The layout of docs/envs.md; if the generator changes, this test says so.
EXPECTED_LAYOUT = """\
S..#...#.#.........#
##.#.#.#.#.#.#####.#
...#.#...#.#.#...#.#
.###.#####.#.#.#.#.#
...#.......#...#.#.#
##.#########.###.#.#
.#.........#.#...#.#
.#########.#.#.###.#
...........#.#.#.#.#
.###########.#.#.#.#
.#.....#.....#.#.#.#
.#.###.#######.#.#.#
.#.#...#...#...#...#
.#.#.###.#.#.###.###
.#.#.#...#...#.#.#.#
.#.#.###.#####.#.#.#
...#.....#.#.....#.#
##########.#.#####.#
...................#
##################.G"""

MOVES = {0: (-1, 0), 1: (1, 0), 2: (0, -1), 3: (0, 1)}  # up, down, left, right
# The paper's Table 2, (sigma, 2 tau), as docs/envs.md prints it.
TABLE_2 = {
    "thought": (1.0, 50),
    "mountaincar": (0.1, 400),
    "maze": (0.1, 50),
    "hopper": (1.0, 400),
    "halfcheetah": (1.0, 100),
    "ant": (2.0, 50),
}
OBS_DIMS = {
    "maze": 2,
    "open_grid": 2,
    "maze_loops": 2,
    "mountaincar": 2,
    "hopper": 12,
    "halfcheetah": 18,
    "ant": 29,
}
ACTION_DIMS = {  # one-hot for the discrete envs
    "maze": 4,
    "open_grid": 4,
    "maze_loops": 4,
    "mountaincar": 3,
    "hopper": 3,
    "halfcheetah": 6,
    "ant": 8,
}


def bfs_distances(walls: np.ndarray, start=(0, 0)) -> dict[tuple[int, int], int]:
    """Shortest path lengths from ``start`` over free cells (4-neighbourhood)."""
    dist = {start: 0}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES.values():
            n = (r + dr, c + dc)
            inside = 0 <= n[0] < walls.shape[0] and 0 <= n[1] < walls.shape[1]
            if inside and not walls[n] and n not in dist:
                dist[n] = dist[(r, c)] + 1
                queue.append(n)
    return dist


def free_cells(walls: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(~walls), strict=True)}


def expected_move(walls, pos, action):
    dr, dc = MOVES[action]
    r, c = pos[0] + dr, pos[1] + dc
    if 0 <= r < walls.shape[0] and 0 <= c < walls.shape[1] and not walls[r, c]:
        return (r, c)
    return pos


def random_policy(env, seed: int):
    """A TorchRL policy drawing uniform actions from its own generator."""
    gen = torch.Generator().manual_seed(seed)
    # The base env's spec: RoundTransform currently drops the action bounds.
    spec = env.base_env.action_spec

    def policy(td):
        if spec.dtype == torch.int64:  # one-hot
            index = torch.randint(spec.shape[-1], (), generator=gen)
            action = torch.nn.functional.one_hot(index, spec.shape[-1])
        else:
            low, high = spec.space.low, spec.space.high
            action = low + (high - low) * torch.rand(spec.shape, generator=gen)
        return td.set("action", action.to(spec.dtype))

    return policy


class TestRegistration:
    def test_ids_are_registered(self):
        assert set(ENV_IDS) <= set(gym.registry)
        assert len(ENV_IDS) == 7

    def test_registering_again_is_a_no_op(self):
        before = {env_id: gym.registry[env_id] for env_id in ENV_IDS}
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # gymnasium warns when overriding
            register_envs()
            register_envs()
        assert all(gym.registry[i] is spec for i, spec in before.items())

    @pytest.mark.parametrize(
        "env_id, steps",
        [
            ("MaxCondDiv/Maze-v0", 1000),
            ("MaxCondDiv/OpenGrid-v0", 1000),
            ("MaxCondDiv/MountainCarLong-v0", 500),
            ("MaxCondDiv/Hopper-v0", 1000),
            ("MaxCondDiv/HalfCheetah-v0", 1000),
            ("MaxCondDiv/Ant-v0", 1000),
        ],
    )
    def test_time_limit(self, env_id, steps):
        assert gym.spec(env_id).max_episode_steps == steps

    @pytest.mark.parametrize("env_id", ENV_IDS)
    def test_gymnasium_env_checker(self, env_id):
        env = gym.make(env_id)
        # MountainCar and MuJoCo render through pygame / OpenGL: not installed here.
        check_env(env.unwrapped, skip_render_check="Maze" not in env_id)
        env.close()

    @pytest.mark.parametrize(
        "env_id", ["MaxCondDiv/MountainCarLong-v0", "MaxCondDiv/Hopper-v0"]
    )
    def test_same_seed_same_trajectory(self, env_id):
        def run(seed):
            env = gym.make(env_id)
            env.action_space.seed(123)
            obs, _ = env.reset(seed=seed)
            trajectory = [obs]
            for _ in range(60):
                trajectory.append(env.step(env.action_space.sample())[0])
            return np.stack(trajectory)

        np.testing.assert_array_equal(run(0), run(0))
        assert not np.array_equal(run(0), run(1))  # the seed matters

    def test_mountaincar_truncates_at_500(self):
        env = gym.make("MaxCondDiv/MountainCarLong-v0")
        env.reset(seed=0)
        flags = [env.step(1)[2:4] for _ in range(500)]  # no push: no flag
        assert flags[-1] == (False, True)
        assert not any(terminated or truncated for terminated, truncated in flags[:-1])


class TestMazeLayout:
    def test_layout_is_the_documented_one(self):
        assert layout_to_text(MAZE_WALLS) == EXPECTED_LAYOUT
        assert MAZE_WALLS.shape == (20, 20) and MAZE_WALLS.dtype == bool
        assert not MAZE_WALLS.flags.writeable

    @pytest.mark.parametrize("seed", [0, 1, 2, 7])
    def test_every_free_cell_is_reachable(self, seed):
        walls = make_maze_walls(20, seed)
        assert not walls[0, 0] and not walls[19, 19]
        assert set(bfs_distances(walls)) == free_cells(walls)

    @pytest.mark.parametrize("seed", [0, 3])
    def test_is_a_perfect_maze(self, seed):
        # A tree: one edge fewer than free cells (connected + acyclic).
        walls = make_maze_walls(20, seed)
        free = ~walls
        edges = (free[1:] & free[:-1]).sum() + (free[:, 1:] & free[:, :-1]).sum()
        assert edges == free.sum() - 1
        assert 150 < free.sum() < 300  # a maze, not a wall block or an open room

    def test_goal_is_far(self):
        dist = bfs_distances(MAZE_WALLS)
        assert dist[(19, 19)] == 138
        assert dist[(19, 19)] > 3 * 38  # far longer than the open-grid distance

    def test_seeds_differ_and_sizes(self):
        assert not np.array_equal(make_maze_walls(seed=0), make_maze_walls(seed=1))
        for size in (2, 4, 8):
            walls = make_maze_walls(size, 0)
            assert walls.shape == (size, size)
            assert set(bfs_distances(walls)) == free_cells(walls)

    @pytest.mark.parametrize("size", [5, 0, -2])
    def test_bad_size(self, size):
        with pytest.raises(ValueError, match=f"size must be even and >= 2, got {size}"):
            make_maze_walls(size)


class TestMazeEnv:
    def test_first_moves(self):
        env = MazeEnv()
        obs, info = env.reset(seed=0)
        np.testing.assert_array_equal(info["position"], [0, 0])
        assert obs.dtype == np.float32
        for action in (0, 2, 1):  # up, left: border; down: (1, 0) is a wall
            obs, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_array_equal(obs, [0, 0])
            assert (reward, terminated, truncated) == (0.0, False, False)
        obs, *_ = env.step(3)  # right: free
        np.testing.assert_array_equal(obs, [0, 1])

    @pytest.mark.parametrize("layout", ["maze", "open"])
    def test_moves_follow_an_independent_model(self, layout):
        env = MazeEnv(layout)
        walls = env.walls
        assert walls.any() == (layout == "maze")
        rng = np.random.default_rng(0)
        env.reset(seed=0)
        pos, blocked, moved = (0, 0), 0, 0
        for action in rng.integers(0, 4, 5000):
            obs, reward, *_ = env.step(action)
            new = expected_move(walls, pos, int(action))
            assert tuple(obs.astype(int)) == new and reward == 0.0
            assert not walls[new]
            blocked += new == pos
            moved += new != pos
            pos = new
        assert blocked > 100 and moved > 100  # both branches were exercised

    def test_open_grid_moves_down(self):
        env = MazeEnv("open")
        env.reset()
        np.testing.assert_array_equal(env.step(1)[0], [1, 0])

    def test_resets_to_start_every_1000_steps(self):
        env = gym.make("MaxCondDiv/Maze-v0")
        env.reset(seed=0)
        rng = np.random.default_rng(1)
        for t in range(1, 1001):
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
            assert not terminated and truncated == (t == 1000)
        assert obs.any()  # the walk left the start
        obs, _ = env.reset()
        np.testing.assert_array_equal(obs, [0, 0])

    def test_render_ansi(self):
        env = MazeEnv(render_mode="ansi")
        env.reset()
        env.step(3)
        text = env.render()
        assert text.split("\n")[0] == "SA.#...#.#.........#"
        assert MazeEnv().render() is None

    def test_bad_layout(self):
        with pytest.raises(ValueError, match="must be 'maze', 'loops' or 'open'"):
            MazeEnv("spiral")

    def test_bad_render_mode(self):
        with pytest.raises(ValueError, match="render_mode must be None or 'ansi'"):
            MazeEnv(render_mode="human")

    @pytest.mark.parametrize("action", [4, -1])
    def test_bad_action(self, action):
        env = MazeEnv()
        env.reset()
        with pytest.raises(
            ValueError, match=rf"action must be in \[0, 4\), got {action}"
        ):
            env.step(action)


class TestMakeEnv:
    @pytest.mark.parametrize("name", ENV_NAMES)
    def test_specs_dims_and_dtypes(self, name):
        env = make_env(name)
        check_env_specs(env)
        obs = env.observation_spec["observation"]
        assert obs.shape == (OBS_DIMS[name],) and obs.dtype == torch.float32
        assert env.action_spec.shape == (ACTION_DIMS[name],)
        assert env.full_reward_spec["intrinsic_reward"].shape == (1,)

    @pytest.mark.parametrize("name", ["hopper", "mountaincar"])
    def test_rounding_keeps_the_spec_bounds(self, name):
        env, base = make_env(name), make_env(name, rounding=False)
        assert env.action_spec == base.action_spec
        assert env.observation_spec == base.observation_spec

    @pytest.mark.parametrize("name", ["maze", "mountaincar", "halfcheetah"])
    def test_same_seed_same_rollout(self, name):
        def run(seed):
            env = make_env(name, seed=seed)
            return env.rollout(40, random_policy(env, 5), break_when_any_done=False)

        a, b = run(0), run(0)
        torch.testing.assert_close(a["next", "observation"], b["next", "observation"])
        torch.testing.assert_close(a["next", "reward"], b["next", "reward"])
        assert (a["next", "reward"][2:] != 0).any()  # a real reward, not zeros
        if name != "maze":  # the maze's start does not depend on the seed
            assert not torch.equal(a["observation"][0], run(1)["observation"][0])

    def test_paper_defaults_reach_the_transform(self):
        assert PAPER_CCSD == TABLE_2
        for name in ENV_NAMES:
            transform = make_env(name).transform[-1]
            assert isinstance(transform, MaxCondDivTransform)
            maze_like = name in ("open_grid", "maze_loops")
            sigma, window = TABLE_2["maze" if maze_like else name]
            assert paper_ccsd(name) == (sigma, window // 2)
            assert (transform.sigma, transform.sigma_y) == (sigma, sigma)
            assert 2 * transform.tau == window
        custom = make_env("ant", tau=7, sigma=0.5).transform[-1]
        assert (custom.tau, custom.sigma) == (7, 0.5)

    def test_composition(self):
        hopper = make_env("hopper").transform
        assert [type(t).__name__ for t in hopper] == [
            "DoubleToFloat",
            "RoundTransform",
            "MaxCondDivTransform",
        ]
        maze = make_env("maze", rounding=False, maxconddiv=False).transform
        assert len(maze) == 0
        rounding = make_env("mountaincar").transform[0]
        assert isinstance(rounding, RoundTransform) and rounding.in_keys_inv == []

    def test_rounding(self):
        def is_rounded(x):
            return bool(
                ((x.double() * 100 - (x.double() * 100).round()).abs()).max() < 1e-3
            )

        rounded = make_env("mountaincar", maxconddiv=False).rollout(20)
        raw = make_env("mountaincar", rounding=False, maxconddiv=False).rollout(20)
        assert is_rounded(rounded["next", "observation"])
        assert not is_rounded(raw["next", "observation"])

    def test_reward_modes(self):
        data = make_env("mountaincar").rollout(10)
        torch.testing.assert_close(
            data["next", "reward"], data["next", "intrinsic_reward"]
        )
        assert (data["next", "extrinsic_reward"] == -1).all()
        kept = make_env("mountaincar", replace_reward=False).rollout(10)
        assert (kept["next", "reward"] == -1).all()
        assert "extrinsic_reward" not in kept["next"].keys()

    def test_categorical_actions(self):
        env = make_env("maze", categorical_action_encoding=True)
        check_env_specs(env)
        assert env.action_spec.shape == () and env.action_spec.space.n == 4

    def test_terminate_when_unhealthy(self):
        def gym_env(env):
            return env.base_env._env.unwrapped

        assert gym_env(make_env("hopper"))._terminate_when_unhealthy is False
        assert gym_env(make_env("ant"))._terminate_when_unhealthy is False
        dying = make_env("hopper", terminate_when_unhealthy=True, maxconddiv=False)
        assert gym_env(dying)._terminate_when_unhealthy is True
        data = dying.rollout(300, random_policy(dying, 0))
        assert data["next", "terminated"][-1] and data.shape[0] < 300  # it fell
        living = make_env("hopper", maxconddiv=False)
        data = living.rollout(300, random_policy(living, 0))
        assert data.shape[0] == 300 and not data["next", "done"].any()

    @pytest.mark.parametrize("name", ["halfcheetah", "maze", "mountaincar"])
    def test_terminate_when_unhealthy_without_a_health_condition(self, name):
        with pytest.raises(
            ValueError, match=f"terminate_when_unhealthy=True: '{name}'"
        ):
            make_env(name, terminate_when_unhealthy=True)

    def test_bad_name(self):
        with pytest.raises(ValueError, match="'maze', 'open_grid', 'mountaincar'"):
            make_env("thought")

    @pytest.mark.parametrize("option", [{"tau": 3}, {"sigma": 0.5}])
    def test_maxconddiv_options_without_maxconddiv(self, option):
        with pytest.raises(ValueError, match="tau and sigma .* maxconddiv is False"):
            make_env("maze", maxconddiv=False, **option)

    def test_picklable_constructor(self):
        factory = functools.partial(make_env, "hopper", seed=1)
        clone = pickle.loads(pickle.dumps(factory))
        a = factory().rollout(5, random_policy(factory(), 0))
        b = clone().rollout(5, random_policy(clone(), 0))
        torch.testing.assert_close(a["next", "observation"], b["next", "observation"])

    @pytest.mark.slow
    def test_parallel_env(self):
        """Each worker's rewards are the (log-domain: sigma = 0.1 on integer
        cells underflows plain sums) reference of its own stream, tau = 25."""
        env = ParallelEnv(2, functools.partial(make_env, "maze"))
        try:
            check_env_specs(env)
            data = env.rollout(60)
        finally:
            env.close()
        assert data["next", "intrinsic_reward"].shape == (2, 60, 1)
        assert not torch.equal(data["action"][0], data["action"][1])
        for row in data.unbind(0):
            expected = log_window_rewards(*reference_inputs(row, False), 25, 0.1)
            assert (np.abs(expected) > 0.05).mean() > 0.5  # not a zero reward
            got = row["next", "intrinsic_reward"].squeeze(-1).double().numpy()
            np.testing.assert_allclose(got, expected, rtol=REWARD_RTOL, atol=1e-6)
            np.testing.assert_array_equal(
                row["next", "reward"], row["next", "intrinsic_reward"]
            )


# float32 rewards of the float64 incremental path: measured <= 5.5e-8 relative
# off the reference; sigma 1 / 3000 off (1.5005 for 1.5) moves them >= 5e-4.
REWARD_RTOL = 1e-6
# long enough that the window (2 tau) fills and slides
PAPER_STEPS = {"mountaincar": 410, "maze": 60, "ant": 60}


def reference_inputs(data, continuous: bool):
    """``(s_t, a_t, s_{t+1}, done)`` of a rollout ``[T]`` as numpy arrays; the
    continuous actions rounded to two decimals, as the env received them."""
    action = data["action"].double().numpy()
    return (
        data["observation"].double().numpy(),
        np.round(action, 2) if continuous else action,
        data["next", "observation"].double().numpy(),
        data["next", "done"].numpy(),
    )


@pytest.fixture(scope="module", params=list(PAPER_STEPS))
def paper_rollout(request):
    """``make_env(name)`` (seed 0) under a random policy, and the same steps of
    the env without rounding and MaxCondDiv (fed the rounded actions that the
    first env's base received)."""
    name = request.param
    env = make_env(name)
    steps = PAPER_STEPS[name]
    data = env.rollout(steps, random_policy(env, 3), break_when_any_done=False)
    continuous = env.base_env.action_spec.dtype.is_floating_point
    sent = iter(data["action"].round(decimals=2) if continuous else data["action"])
    raw_env = make_env(name, rounding=False, maxconddiv=False)
    raw = raw_env.rollout(
        steps, lambda td: td.set("action", next(sent)), break_when_any_done=False
    )
    return name, continuous, data, raw


class TestPaperConfigurations:
    """``make_env`` as the paper runs it: observations (and continuous actions)
    rounded to two decimals, then MaxCondDiv with Table 2's sigma and 2 tau, and
    sigma_y = sigma; the rewards are the reference's on the rounded values."""

    def test_observations_are_the_env_s_rounded_to_two_decimals(self, paper_rollout):
        name, _, data, raw = paper_rollout
        for key in ("observation", ("next", "observation")):
            raw_obs = raw[key].double().numpy()
            np.testing.assert_allclose(
                data[key].double().numpy(), np.round(raw_obs, 2), rtol=0, atol=1e-6
            )
            if name != "maze":  # the maze's cells are integers: nothing to round
                assert np.abs(raw_obs - np.round(raw_obs, 2)).max() > 1e-3

    def test_rewards_equal_the_reference(self, paper_rollout):
        name, continuous, data, raw = paper_rollout
        sigma, window = TABLE_2[name]
        assert data["next", "done"].sum() == 0  # one episode, window never emptied
        expected = log_window_rewards(
            *reference_inputs(data, continuous), window // 2, sigma
        )
        assert (np.abs(expected[1:]) > 1e-2).mean() > 0.5  # not a zero reward
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, expected, rtol=REWARD_RTOL, atol=1e-7)
        if name != "maze":  # (sigma = 0.1 on integer cells: plain sums underflow)
            head = reference_inputs(data[:40], continuous)
            plain = window_rewards(*head, window // 2, sigma)  # tests/reference.py
            np.testing.assert_allclose(got[:40], plain, rtol=REWARD_RTOL, atol=1e-7)
        # reward-free: "reward" is the intrinsic one, the env's reward is kept
        np.testing.assert_array_equal(
            data["next", "reward"], data["next", "intrinsic_reward"]
        )
        torch.testing.assert_close(
            data["next", "extrinsic_reward"], raw["next", "reward"]
        )

    def test_a_wrong_setting_would_fail(self, paper_rollout):
        """The comparison above tells the paper's settings from near ones: sigma
        off by 1 / 3000, the window one pair shorter, the raw observations or
        (continuous envs) the unrounded actions."""
        name, continuous, data, raw = paper_rollout
        sigma, window = TABLE_2[name]
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        s_t, a_t, s_next, done = reference_inputs(data, continuous)
        tau = window // 2
        wrong = [
            ("sigma", (s_t, a_t, s_next, done), tau, sigma * (1 + 1 / 3000)),
            ("tau", (s_t, a_t, s_next, done), tau - 1, sigma),
        ]
        if name != "maze":  # (integer cells: rounding changes nothing)
            raw_s_t = raw["observation"].double().numpy()
            raw_s_next = raw["next", "observation"].double().numpy()
            inputs = (raw_s_t, a_t, raw_s_next, done)
            wrong.append(("raw observations", inputs, tau, sigma))
        if continuous:
            inputs = (s_t, data["action"].double().numpy(), s_next, done)
            wrong.append(("unrounded actions", inputs, tau, sigma))
        for what, inputs, wrong_tau, wrong_sigma in wrong:
            other = log_window_rewards(*inputs, wrong_tau, wrong_sigma)
            assert not np.allclose(got, other, rtol=REWARD_RTOL, atol=1e-7), what
