"""make_rnd and IntrinsicRewardAdapter: TorchRL's RND on the reward contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.transforms import RNDTransform, StepCounter
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv.intrinsic import IntrinsicRewardAdapter
from torchrl_maxconddiv.rnd import make_rnd


def mlp_reference(net, v):
    """The Linear/ReLU stack in float64 from its weights."""
    out = np.asarray(v, dtype=np.float64)
    for layer in net:
        if isinstance(layer, torch.nn.Linear):
            out = layer.weight.detach().double().numpy() @ out
            out = out + layer.bias.detach().double().numpy()
        else:
            out = np.maximum(out, 0.0)
    return out


class TestMakeRnd:
    def test_reward_is_the_prediction_error(self):
        torch.manual_seed(0)
        transform, _ = make_rnd(
            3, hidden=16, feature_dim=8, normalize_obs=False, normalize_reward=False
        )
        env = TransformedEnv(DriftEnv(max_steps=6), transform)
        check_env_specs(env)
        data = env.rollout(10, break_when_any_done=False)
        rnd = transform.inner
        expected = [
            np.mean(
                (
                    mlp_reference(rnd.predictor_network, s)
                    - mlp_reference(rnd.target_network, s)
                )
                ** 2
            )
            for s in data["next", "observation"].numpy()
        ]
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        assert min(expected) > 1e-4
        np.testing.assert_allclose(got, expected, rtol=1e-5)
        assert "_rnd_reward" not in data["next"].keys()

    def test_equals_torchrls_own_transform(self):
        torch.manual_seed(1)
        transform, _ = make_rnd(3, hidden=16, feature_dim=8)
        plain = RNDTransform(
            transform.inner.target_network, transform.inner.predictor_network
        )
        a = TransformedEnv(DriftEnv(max_steps=50, seed=3), transform)
        b = TransformedEnv(DriftEnv(max_steps=50, seed=3), plain)
        a.train(), b.train()
        torch.manual_seed(2)
        ra = a.rollout(8)["next", "intrinsic_reward"]
        torch.manual_seed(2)
        rb = b.rollout(8)["next", "intrinsic_reward"]
        assert ra.abs().min() > 1e-4
        torch.testing.assert_close(ra, rb)

    def test_statistics_update_in_training_mode_only(self):
        transform, loss = make_rnd(3, hidden=16, feature_dim=8)
        rms = transform.inner.obs_rms
        assert loss.obs_rms is rms  # one set of statistics for both
        env = TransformedEnv(DriftEnv(max_steps=50), transform)
        count = float(rms.count)
        env.rollout(5)  # attached: eval mode
        assert float(rms.count) == count
        env.train()
        data = env.rollout(5)
        assert float(rms.count) == pytest.approx(count + 5)
        torch.testing.assert_close(
            rms.mean.double(),
            data["next", "observation"].double().mean(0),
            rtol=1e-3,
            atol=1e-3,
        )

    def test_the_loss_trains_the_transforms_predictor(self):
        torch.manual_seed(4)
        transform, loss = make_rnd(
            3, hidden=32, feature_dim=8, update_fraction=1.0, normalize_reward=False
        )
        env = TransformedEnv(DriftEnv(max_steps=50, seed=5), transform)
        env.train()
        data = env.rollout(32)
        env.eval()
        probe = data.exclude(("next", "intrinsic_reward"))
        before = float(transform(probe.clone())["next", "intrinsic_reward"].mean())
        optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
        for _ in range(100):
            optim.zero_grad()
            loss(data)["loss_predictor"].backward()
            optim.step()
        after = float(transform(probe.clone())["next", "intrinsic_reward"].mean())
        assert after < 0.2 * before

    def test_reward_modes_and_batched_env(self):
        transform, _ = make_rnd(3, hidden=16, feature_dim=8, beta=0.5)
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), transform)
        check_env_specs(env)
        data = env.rollout(4)
        torch.testing.assert_close(
            data["next", "reward"],
            -data["next", "observation"].norm(dim=-1, keepdim=True)
            + 0.5 * data["next", "intrinsic_reward"],
        )
        assert data["next", "intrinsic_reward"].abs().min() > 1e-4


class TestIntrinsicRewardAdapter:
    def test_errors(self):
        with pytest.raises(TypeError, match="torchrl Transform"):
            IntrinsicRewardAdapter(torch.nn.Linear(2, 2), "r")
        with pytest.raises(ValueError, match="inner_key must differ"):
            IntrinsicRewardAdapter(StepCounter(), "intrinsic_reward")

    def test_non_finite_observation_names_the_key(self):
        transform, _ = make_rnd(3, hidden=8, feature_dim=4)
        env = TransformedEnv(DriftEnv(max_steps=20, nan_at=2), transform)
        with pytest.raises(ValueError, match=r"non-finite.*\['observation'\]"):
            env.rollout(4)
