"""RoundTransform: the paper's two-decimal observation and action noise."""

from __future__ import annotations

import pytest
import torch
from envs_for_tests import DriftEnv
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform, RoundTransform


def is_rounded(value: torch.Tensor, decimals: int = 2) -> bool:
    scaled = value.double() * 10**decimals
    return bool((scaled - scaled.round()).abs().max() < 1e-3)


class TestRoundTransform:
    def test_observations_are_rounded(self):
        env = TransformedEnv(DriftEnv(max_steps=9), RoundTransform(2))
        check_env_specs(env)
        data = env.rollout(12, break_when_any_done=False)
        assert is_rounded(data["observation"]) and is_rounded(
            data["next", "observation"]
        )
        assert not is_rounded(data["observation"], decimals=1)  # not trivially coarse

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
        transform = MaxCondDivTransform(3, 1.0)
        env = TransformedEnv(
            DriftEnv(max_steps=50), Compose(RoundTransform(2), transform)
        )
        env.rollout(4)
        assert transform._window_len.item() == 4
        assert is_rounded(transform._window[:, :4])  # ring slots 0-3 (start = 0)

    def test_batched_env_check(self):
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), RoundTransform(2))
        check_env_specs(env)

    def test_bad_decimals(self):
        with pytest.raises(ValueError, match="decimals"):
            RoundTransform(1.5)
