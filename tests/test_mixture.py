"""MSEE and MaxRényi: the density maths, the cell reward, the mixture runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from test_trainers import (
    assert_equal_nested,
    assert_same_runs,
    run_killed_and_resumed,
    tiny_dqn,
    tiny_ppo,
)
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv.cell_rewards import CellRewardTransform
from torchrl_maxconddiv.density import (
    action_cells,
    cell_distribution,
    default_eps,
    grid_cells,
    msee_reward,
    renyi_reward,
)
from torchrl_maxconddiv.envs import ENV_FACTS, make_env
from torchrl_maxconddiv.evaluation import cell_indices
from torchrl_maxconddiv.grid import Grid
from torchrl_maxconddiv.trainers import (
    ConfigError,
    MixturePolicy,
    RunFolder,
    evaluate_run,
    load_policy,
    train,
)
from torchrl_maxconddiv.trainers.mixture import reward_table
from torchrl_maxconddiv.trainers.run_folder import load_checkpoint

GRID = Grid(dims=(2, 0), lows=(-1.0, 0.0), highs=(1.0, 3.0), bins=(4, 3))


# ------------------------------------------------------------- density maths
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 30))
def test_grid_cells_are_the_evaluation_cells(seed, n):
    """Same cells as ``evaluation.cell_indices``, raveled in C order, values
    outside the ranges included."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-3, 5, size=(n, 3))
    states[::3, 2] = rng.choice(np.linspace(-1, 1, 5), size=states[::3].shape[0])
    expected = np.ravel_multi_index(tuple(cell_indices(states, GRID).T), GRID.bins)
    got = grid_cells(torch.as_tensor(states, dtype=torch.float32), GRID)
    np.testing.assert_array_equal(got.numpy(), expected)


def test_grid_cells_bad_input():
    with pytest.raises(ValueError, match="more than 2 dimensions"):
        grid_cells(torch.rand(4, 2), GRID)
    with pytest.raises(ValueError, match="NaN or inf"):
        grid_cells(torch.tensor([[0.5, 0.0, float("nan")]]), GRID)


def test_action_cells_by_hand():
    one_hot = torch.eye(4)[[2, 0, 3]]
    cells, n = action_cells(one_hot)
    assert n == 4 and cells.tolist() == [2, 0, 3]
    box = torch.tensor([[-1.0, 1.0], [0.2, -0.2], [-5.0, 0.99], [0.0, 0.0]])
    cells, n = action_cells(box, low=-torch.ones(2), high=torch.ones(2), bins=2)
    # per dimension: cell 0 below 0, cell 1 from 0; raveled as d0 * 2 + d1
    assert n == 4 and cells.tolist() == [1, 2, 1, 3]
    with pytest.raises(ValueError, match="bins"):
        action_cells(box, low=-torch.ones(2), high=torch.ones(2), bins=0)


def test_msee_reward_on_a_known_histogram():
    cells = torch.tensor([0, 0, 1, 3, 3, 3, 0, 0])  # counts 4, 1, 0, 3
    p = cell_distribution(cells, 4)
    assert p.tolist() == [0.5, 0.125, 0.0, 0.375]
    eps = default_eps(4)
    assert eps == 0.5
    expected = [1 / 1.0, 1 / 0.625, 1 / 0.5, 1 / 0.875]
    np.testing.assert_allclose(msee_reward(p, eps).numpy(), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="eps"):
        msee_reward(p, 0.0)


@settings(max_examples=30, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(2, 12),
    st.sampled_from([0.3, 0.5, 0.8, 2.0]),
)
def test_renyi_reward_is_the_gradient_of_renyi_entropy(seed, n, alpha):
    """With a tiny eps, the reward is d H_alpha / d p (autograd, float64) for a
    distribution with every cell visited."""
    rng = np.random.default_rng(seed)
    p = torch.tensor(rng.dirichlet(np.ones(n)), dtype=torch.float64)
    p.requires_grad_(True)
    entropy = torch.log((p**alpha).sum()) / (1 - alpha)
    (gradient,) = torch.autograd.grad(entropy, p)
    got = renyi_reward(p.detach(), alpha, eps=1e-300)
    np.testing.assert_allclose(got.numpy(), gradient.numpy(), rtol=1e-9)
    assert (np.diff(got.numpy()[np.argsort(p.detach().numpy())]) <= 1e-12).all()


def test_renyi_reward_bad_order():
    p = torch.tensor([0.5, 0.5], dtype=torch.float64)
    for alpha in (1.0, 0.0, -0.5, math.inf):
        with pytest.raises(ValueError, match="alpha"):
            renyi_reward(p, alpha, 0.1)


# ------------------------------------------------------------- the transform
def maze_table(seed: int = 0) -> torch.Tensor:
    return torch.rand(400, generator=torch.Generator().manual_seed(seed)) + 0.5


def test_state_table_reward_is_the_next_cells_entry():
    table = maze_table()
    grid = ENV_FACTS["maze"].grid
    reward = CellRewardTransform(grid, table, replace_reward=True)
    env = make_env("maze", maxconddiv=False).append_transform(reward)
    check_env_specs(env)
    data = env.rollout(40, break_when_any_done=False)
    nxt = data["next", "observation"].numpy()
    cells = np.ravel_multi_index(tuple(cell_indices(nxt, grid).T), grid.bins)
    expected = table.numpy()[cells]
    intrinsic = data["next", "intrinsic_reward"].squeeze(-1)
    np.testing.assert_array_equal(intrinsic.numpy(), expected)
    assert torch.equal(data["next", "reward"], data["next", "intrinsic_reward"])
    assert "extrinsic_reward" in data["next"].keys()
    assert set(data.keys()) == set(make_env("maze", maxconddiv=False).rollout(2).keys())


def test_state_action_table_on_a_batched_env_with_box_actions():
    grid = ENV_FACTS["hopper"].grid
    table = torch.rand(grid.n_cells, 8, generator=torch.Generator().manual_seed(1))
    low, high = -torch.ones(3), torch.ones(3)
    env = SerialEnv(2, lambda: make_env("hopper", maxconddiv=False))
    env = env.append_transform(
        CellRewardTransform(grid, table, action_low=low, action_high=high, beta=0.5)
    )
    check_env_specs(env)
    data = env.rollout(6, break_when_any_done=False)
    obs = data["observation"].reshape(-1, data["observation"].shape[-1]).numpy()
    cells = np.ravel_multi_index(tuple(cell_indices(obs, grid).T), grid.bins)
    action = data["action"].reshape(-1, 3).numpy()
    bits = (action >= 0).astype(int)
    action_cell = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
    expected = table.numpy()[cells, action_cell].reshape(2, 6)
    intrinsic = data["next", "intrinsic_reward"].squeeze(-1)
    np.testing.assert_array_equal(intrinsic.numpy(), expected)
    mixed = data["next", "extrinsic_reward"] + 0.5 * data["next", "intrinsic_reward"]
    torch.testing.assert_close(data["next", "reward"], mixed)


def test_forward_on_a_trajectory_equals_the_env_side_reward():
    reward = CellRewardTransform(ENV_FACTS["maze"].grid, maze_table(2))
    env = make_env("maze", maxconddiv=False).append_transform(reward)
    data = env.rollout(20, break_when_any_done=False)
    again = reward(data.exclude(("next", "intrinsic_reward")).clone())
    key = ("next", "intrinsic_reward")
    assert torch.equal(again[key], data[key])


def test_bad_tables_name_the_problem():
    grid = ENV_FACTS["maze"].grid
    with pytest.raises(ValueError, match=r"\[400\]"):
        CellRewardTransform(grid, torch.zeros(399))
    with pytest.raises(ValueError, match="floating"):
        CellRewardTransform(grid, torch.zeros(400, dtype=torch.long))
    with pytest.raises(ValueError, match="NaN or inf"):
        CellRewardTransform(grid, torch.full((400,), float("inf")))
    with pytest.raises(ValueError, match="both action_low and action_high"):
        CellRewardTransform(grid, torch.zeros(400, 2), action_low=torch.zeros(1))
    reward = CellRewardTransform(grid, torch.zeros(400))
    with pytest.raises(ValueError, match="keep its shape"):
        reward.set_table(torch.zeros(400, 4))
    reward.set_table(maze_table(3))
    assert torch.equal(reward.table, maze_table(3))


def test_non_finite_observation_names_the_key():
    reward = CellRewardTransform(ENV_FACTS["maze"].grid, maze_table())
    nxt = TensorDict(
        {"observation": torch.tensor([float("nan"), 1.0]), "reward": torch.zeros(1)}
    )
    with pytest.raises(ValueError, match="observation"):
        reward._step(TensorDict({"action": torch.eye(4)[0]}), nxt)


# ------------------------------------------------------------- the mixture
def test_reward_table_of_a_rollout(tmp_path):
    """MSEE's table: 1/(p + eps) of the next states' cells; MaxRényi's: the
    gradient of the state-action distribution's Rényi entropy."""
    grid = ENV_FACTS["maze"].grid
    rng = np.random.default_rng(5)
    nxt = rng.integers(0, 20, size=(50, 2)).astype(np.float32)
    obs = rng.integers(0, 20, size=(50, 2)).astype(np.float32)
    actions = torch.eye(4)[rng.integers(0, 4, size=50)]
    data = TensorDict(
        {
            "observation": torch.as_tensor(obs),
            "action": actions,
            "next": {"observation": torch.as_tensor(nxt)},
        },
        batch_size=[50],
    )
    config = tiny_dqn(env="maze", method="msee")
    state_reward = CellRewardTransform(grid, torch.zeros(400))
    counts = np.zeros(400)
    np.add.at(counts, (nxt[:, 0] * 20 + nxt[:, 1]).astype(int), 1)
    expected = 1 / (counts / 50 + 1 / 20)
    got = reward_table(config, state_reward, data)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)

    config = tiny_dqn(env="maze", method="maxrenyi", renyi_alpha=0.5, density_eps=0.01)
    pair_reward = CellRewardTransform(grid, torch.zeros(400, 4))
    counts = np.zeros((400, 4))
    np.add.at(
        counts,
        ((obs[:, 0] * 20 + obs[:, 1]).astype(int), actions.argmax(-1).numpy()),
        1,
    )
    d = counts / 50
    expected = 1.0 * (d + 0.01) ** -0.5 / (d**0.5).sum()  # alpha/(1-alpha) = 1
    got = reward_table(config, pair_reward, data)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)


class _Constant(torch.nn.Module):
    """A member that always plays one action (one-hot)."""

    def __init__(self, index: int) -> None:
        super().__init__()
        self.index = index

    def forward(self, td):
        td.set("action", torch.eye(4)[self.index].expand(*td.batch_size, 4).clone())
        return td


def test_mixture_policy_draws_each_policy_uniformly_per_step():
    env = make_env("maze", maxconddiv=False)
    mixture = MixturePolicy(env.action_spec, lambda: _Constant(0))
    mixture.members.extend([_Constant(3), _Constant(3), _Constant(3)])
    torch.manual_seed(0)
    td = TensorDict({"observation": torch.zeros(4000, 2)}, batch_size=[4000])
    action = mixture(td)["action"].argmax(-1)
    # random member (1/4 of the steps) plays 3 a quarter of its time
    share = (action == 3).float().mean().item()
    assert abs(share - (3 / 4 + 1 / 16)) < 0.03
    assert abs((action == 0).float().mean().item() - 1 / 16) < 0.015


def mixture_dqn(method: str = "msee", **kw):
    """5 batches per trained policy: 2 trained policies on 1,100 frames
    (2 x 50 density steps, 2 x 500 training)."""
    options = dict(
        env="maze",
        method=method,
        frames=1100,
        mixture_policies=3,
        density_steps=50,
        checkpoint_every=200,
    )
    options.update(kw)
    return tiny_dqn(**options)


@pytest.fixture(scope="module")
def msee_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("msee") / "run"
    config = mixture_dqn()
    return config, path, train(config, path)


def test_msee_run_trains_every_policy_on_its_share(msee_run):
    config, path, metrics = msee_run
    folder = RunFolder(path)
    assert folder.is_finished()
    # checkpoints count the collected frames: 1,100 less the density steps
    assert folder.latest_checkpoint().name == f"frames_{1000:012d}.pt"
    assert metrics["mixture_policies"] == 3 and metrics["density_frames"] == 100
    assert metrics["frames"] == 1100  # density rollouts included
    state = load_checkpoint(RunFolder(path).latest_checkpoint())
    assert len(state["policy"]["members"]) == 2
    assert state["mixture"]["stage_start"] == 500
    first, second = state["policy"]["members"]
    assert any(not torch.equal(first[k], second[k]) for k in first)
    # the last table is MSEE's reward of some visits: in [1/(1+eps), 1/eps]
    table = state["mixture"]["table"]
    eps = default_eps(400)
    assert table.max() <= 1 / eps + 1e-4 and table.min() >= 1 / (1 + eps) - 1e-4
    assert table.std() > 0


def test_msee_policy_is_the_mixture_and_evaluates_again(msee_run):
    config, path, metrics = msee_run
    loaded_config, policy = load_policy(path)
    assert isinstance(policy, MixturePolicy) and len(policy.members) == 2
    again, _ = evaluate_run(path)
    assert again["visited_cells"] == metrics["visited_cells"]


def test_msee_resumes_exactly_across_a_new_policy(msee_run, tmp_path):
    config, path, _ = msee_run
    # killed after 8 batches (the second policy started at batch 5; the last
    # checkpoint was at 600 frames, inside the second policy)
    run_killed_and_resumed(config, tmp_path / "resumed", kill_after=8)
    assert_same_runs(path, tmp_path / "resumed", ("policy",))
    a, b = (
        load_checkpoint(RunFolder(p).latest_checkpoint())["mixture"]
        for p in (path, tmp_path / "resumed")
    )
    for part in (a, b):  # (the buffer's storage past its rows is uninitialised)
        part["inner"].pop("buffer")
    assert_equal_nested(a, b, "mixture")


def test_maxrenyi_on_ppo(tmp_path):
    config = tiny_ppo(
        method="maxrenyi", frames=500, mixture_policies=3, density_steps=50
    )
    metrics = train(config, tmp_path / "run")
    assert metrics["mixture_policies"] == 3 and metrics["density_frames"] == 100
    state = load_checkpoint(RunFolder(tmp_path / "run").latest_checkpoint())
    assert state["mixture"]["table"].shape == (300, 8)
    logged = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert logged["method"] == "maxrenyi"


@pytest.mark.parametrize(
    ("options", "field"),
    [
        (dict(mixture_policies=1), "mixture_policies"),
        (dict(density_steps=0), "density_steps"),
        (dict(density_eps=0.0), "density_eps"),
        (dict(method="maxrenyi", renyi_alpha=1.0), "renyi_alpha"),
        (dict(method="maxrenyi", renyi_action_bins=0), "renyi_action_bins"),
        (dict(frames=299), "frames"),  # 2 x (50 + 100) needed
        (dict(frames=299, mixture_policies=2, density_steps=200), "frames"),
    ],
)
def test_bad_mixture_options_name_the_field(options, field, tmp_path):
    config = mixture_dqn(**options)
    with pytest.raises(ConfigError) as info:
        train(config, tmp_path / "run")
    assert info.value.field == field
    assert not (tmp_path / "run").exists()
