"""RoundTransform: the paper's two-decimal observation and action noise."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from reference import window_rewards
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform


def is_rounded(value: torch.Tensor, decimals: int = 2) -> bool:
    scaled = value.double() * 10**decimals
    return bool((scaled - scaled.round()).abs().max() < 1e-3)


def uniform_policy(seed: int, scale: float = 1.0):
    """Actions in ``[-scale, scale]^2`` from the policy's own generator."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        return td.set(
            "action", scale * (2 * torch.rand(*td.shape, 2, generator=gen) - 1)
        )

    return policy


def nearest(value: torch.Tensor, decimals: int = 2) -> np.ndarray:
    """An independent rounding to ``decimals`` places, in float64."""
    return np.round(value.double().numpy(), decimals)


class TestRoundTransform:
    @pytest.mark.parametrize("decimals", [None, 1, 3])
    def test_observations_are_the_env_s_rounded_to_nearest(self, decimals):
        """Each observation is the env's own, rounded to the nearest multiple of
        10**-decimals (default 2, the paper's), at reset and after every step."""
        args = () if decimals is None else (decimals,)
        places = 2 if decimals is None else decimals
        env = TransformedEnv(
            DriftEnv(max_steps=9, seed=3), RoundTransform(*args, action_keys=[])
        )
        check_env_specs(env)
        env.set_seed(3)
        data = env.rollout(12, uniform_policy(0), break_when_any_done=False)
        raw_env = DriftEnv(max_steps=9, seed=3)
        raw_env.set_seed(3)
        raw = raw_env.rollout(12, uniform_policy(0), break_when_any_done=False)
        assert raw["next", "done"].sum() == 1  # a reset inside the rollout, too
        for key in ("observation", ("next", "observation")):
            np.testing.assert_allclose(
                data[key].double().numpy(), nearest(raw[key], places), atol=1e-6
            )
            step = 10.0**-places  # the raw values are not on the grid already
            assert (
                np.abs(raw[key].double().numpy() - nearest(raw[key], places)).max()
                > step / 10
            )

    def test_actions_are_rounded_on_the_way_in(self):
        seen = []
        base = DriftEnv(max_steps=9)
        original_step = base._step

        def spy(tensordict):
            seen.append(tensordict["action"].clone())
            return original_step(tensordict)

        base._step = spy
        env = TransformedEnv(base, RoundTransform(1))
        data = env.rollout(5)
        assert all(is_rounded(a, 1) for a in seen)
        # the rollout keeps the policy's own (unrounded) action
        assert not is_rounded(data["action"], 1)
        torch.testing.assert_close(torch.stack(seen), data["action"].round(decimals=1))

    def test_window_sees_rounded_values(self):
        """Placed before MaxCondDiv: the rewards are the reference's on the
        rounded observations and the rounded actions (the policy's own, recorded
        in the rollout, would give other rewards)."""
        transform = MaxCondDivTransform(3, 1.0)
        env = TransformedEnv(
            DriftEnv(max_steps=50), Compose(RoundTransform(2), transform)
        )
        data = env.rollout(12, uniform_policy(1, scale=0.05))
        assert transform.window_state["length"].item() == 6
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        inputs = [
            data["observation"],
            nearest(data["action"]),
            data["next", "observation"],
        ]
        expected = window_rewards(*inputs, data["next", "done"], 3, 1.0)
        assert (np.abs(expected[1:]) > 0.02).all()  # not a zero reward
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
        unrounded = window_rewards(
            data["observation"],
            data["action"],
            data["next", "observation"],
            data["next", "done"],
            3,
            1.0,
        )
        assert not np.allclose(got, unrounded, rtol=1e-6, atol=1e-7)

    def test_batched_env_check(self):
        """Inside a SerialEnv: each sub-env's own observations, rounded."""
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), RoundTransform(2))
        raw_env = SerialEnv(2, [DriftEnv, DriftEnv])

        def still(td):  # zero actions: on the grid, so both envs get the same
            return td.set("action", torch.zeros(2, 2))

        data, raw = env.rollout(5, still), raw_env.rollout(5, still)
        check_env_specs(env)
        assert data.shape == (2, 5)
        for key in ("observation", ("next", "observation")):
            np.testing.assert_allclose(
                data[key].double().numpy(), nearest(raw[key]), atol=1e-6
            )
            assert not is_rounded(raw[key])

    @pytest.mark.parametrize("decimals", [1.5, True, "2", None])
    def test_bad_decimals(self, decimals):
        with pytest.raises(ValueError, match="decimals must be an integer"):
            RoundTransform(decimals)
