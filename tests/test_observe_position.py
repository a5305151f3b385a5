"""The root-position option: ``SplitPosition``, ``make_env(observe_position=...)``
and ``RunConfig.observe_position`` (issue 13, section 4: the paper's
observations leave the root's x, Ant's x and y, out)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import SplitPosition
from torchrl_maxconddiv.envs import env_facts, full_state, make_env
from torchrl_maxconddiv.trainers import default_config
from torchrl_maxconddiv.trainers.config import ConfigError
from torchrl_maxconddiv.trainers.evaluate import evaluate_policy
from torchrl_maxconddiv.trainers.logs import TrainStats
from torchrl_maxconddiv.trainers.train_env import make_train_env

MUJOCO = ("hopper", "halfcheetah", "ant")
#: gymnasium's (and the paper's) observation widths without the position
PAPER_WIDTHS = {"hopper": 11, "halfcheetah": 17, "ant": 27}


class TestSplitPosition:
    @pytest.mark.parametrize("dims", [1, 2, 3])
    def test_moves_the_leading_entries(self, dims):
        gen = torch.Generator().manual_seed(dims)
        obs = torch.randn(4, 7, 5, generator=gen)
        td = TensorDict({"observation": obs.clone()}, batch_size=[4, 7])
        out = SplitPosition(dims)(td)
        torch.testing.assert_close(out["position"], obs[..., :dims], rtol=0, atol=0)
        torch.testing.assert_close(out["observation"], obs[..., dims:], rtol=0, atol=0)
        torch.testing.assert_close(full_state(out), obs, rtol=0, atol=0)

    def test_specs_of_a_bounded_box(self):
        low = torch.tensor([-1.0, -2.0, -3.0, -4.0])
        high = torch.tensor([1.5, 2.5, 3.5, 4.5])
        spec = Composite(observation=Bounded(low=low, high=high))
        out = SplitPosition(1).transform_observation_spec(spec.clone())
        assert isinstance(out["position"], Bounded)
        assert torch.equal(out["position"].space.low, low[:1])
        assert torch.equal(out["observation"].space.high, high[1:])

    def test_specs_of_an_unbounded_box(self):
        spec = Composite(observation=Unbounded(shape=(3, 6), dtype=torch.float64))
        out = SplitPosition(2).transform_observation_spec(spec.clone())
        assert out["position"].shape == (3, 2)
        assert out["observation"].shape == (3, 4)
        assert out["observation"].dtype == torch.float64

    def test_env_specs_and_rollout(self):
        env = TransformedEnv(GymEnv("Pendulum-v1"), SplitPosition(1))
        check_env_specs(env, seed=0)
        plain = GymEnv("Pendulum-v1")
        env.set_seed(3)
        plain.set_seed(3)
        torch.manual_seed(0)
        split = env.rollout(6)
        torch.manual_seed(0)
        whole = plain.rollout(6)
        for key in ("observation", ("next", "observation")):
            root = split if key == "observation" else split["next"]
            torch.testing.assert_close(full_state(root), whole[key])

    @pytest.mark.parametrize("dims", [0, -1, 1.0, True])
    def test_bad_dims(self, dims):
        with pytest.raises(ValueError, match="dims"):
            SplitPosition(dims)

    def test_nothing_left(self):
        env = GymEnv("Pendulum-v1")  # 3 entries
        with pytest.raises(ValueError, match="nothing would be left"):
            _ = TransformedEnv(env, SplitPosition(3)).observation_spec


class TestMakeEnv:
    @pytest.mark.parametrize("name", MUJOCO)
    def test_paper_observation_and_full_state(self, name):
        split = make_env(name, seed=5, observe_position=False, maxconddiv=False)
        whole = make_env(name, seed=5, maxconddiv=False)
        width = split.observation_spec["observation"].shape[-1]
        assert width == PAPER_WIDTHS[name]
        dims = env_facts(name).position_dims
        assert split.observation_spec["position"].shape[-1] == dims
        torch.manual_seed(1)
        a = split.rollout(20)
        torch.manual_seed(1)
        b = whole.rollout(20)
        torch.testing.assert_close(a["action"], b["action"])
        torch.testing.assert_close(full_state(a["next"]), b["next", "observation"])
        # the position moves, so it was worth keeping for the evaluation
        assert a["next", "position"].std() > 0

    @pytest.mark.parametrize("name", MUJOCO)
    def test_reward_reads_the_paper_observation(self, name):
        env = make_env(name, seed=0, observe_position=False, tau=5, sigma=1.0)
        check_env_specs(env, seed=0)
        env.rollout(3)
        window = env.transform[-1].window_state["window"]
        width = 2 * PAPER_WIDTHS[name] + env.action_spec.shape[-1]
        assert window.shape[0] == width

    @pytest.mark.parametrize("name", ["maze", "mountaincar", "open_grid"])
    def test_no_position(self, name):
        with pytest.raises(ValueError, match="observe_position"):
            make_env(name, observe_position=False)


class TestRunConfig:
    def test_refused_without_a_position(self):
        with pytest.raises(ConfigError, match="observe_position"):
            default_config("mountaincar", observe_position=False).check()

    @pytest.mark.parametrize("method", ["msee", "maxrenyi"])
    def test_refused_for_grid_densities(self, method):
        with pytest.raises(ConfigError, match="observe_position"):
            default_config("hopper", method, observe_position=False).check()

    def test_refused_not_a_bool(self):
        with pytest.raises(ConfigError, match="observe_position"):
            default_config("hopper", observe_position="no").check()

    def test_train_env_and_stats(self):
        config = default_config("ant", num_envs=3, seed=2, observe_position=False)
        whole_config = default_config("ant", num_envs=3, seed=2)
        env, whole = make_train_env(config), make_train_env(whole_config)
        assert env.observation_spec["observation"].shape == (3, 27)
        assert env.observation_spec["position"].shape == (3, 2)
        torch.manual_seed(4)
        a = env.rollout(30)
        torch.manual_seed(4)
        b = whole.rollout(30)
        torch.testing.assert_close(full_state(a), b["observation"])
        # the intrinsic reward sees another input: the rewards differ
        assert not torch.allclose(a["next", "reward"], b["next", "reward"])
        stats, whole_stats = TrainStats("ant"), TrainStats("ant")
        logger = _NullLogger()
        stats.log_batch(logger, a, 90)
        whole_stats.log_batch(logger, b, 90)
        assert stats.visited.sum() > 1
        np.testing.assert_array_equal(stats.visited, whole_stats.visited)

    def test_evaluation_counts_the_full_state(self):
        config = default_config("hopper", seed=1, observe_position=False)
        whole = default_config("hopper", seed=1)
        metrics, episodes = evaluate_policy(config, None, 300)
        whole_metrics, whole_episodes = evaluate_policy(whole, None, 300)
        assert episodes[0].shape[-1] == 12
        for x, y in zip(episodes, whole_episodes, strict=True):
            np.testing.assert_array_equal(x, y)
        assert metrics["visited_cells"] == whole_metrics["visited_cells"]


class _NullLogger:
    def log_scalar(self, *args, **kwargs) -> None:
        pass
