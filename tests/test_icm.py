"""ICMModule, ICMTransform and ICMLoss against plain float64 formulas."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from tensordict import TensorDict
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv.icm import ICMLoss, ICMModule, ICMTransform


def mlp_reference(layers, v):
    """Linear -> ReLU -> Linear in float64 from the module's weights."""
    w1, b1 = (t.detach().double().numpy() for t in (layers[0].weight, layers[0].bias))
    w2, b2 = (t.detach().double().numpy() for t in (layers[2].weight, layers[2].bias))
    return w2 @ np.maximum(w1 @ v + b1, 0.0) + b2


def forward_error_reference(icm, s, a, s2):
    phi, phi2 = mlp_reference(icm.encoder, s), mlp_reference(icm.encoder, s2)
    predicted = mlp_reference(icm.forward_model, np.concatenate([phi, a]))
    return float(np.sum((predicted - phi2) ** 2))


def rollout_reference(icm, data, eta):
    flat = data.reshape(-1)
    return np.array(
        [
            0.5
            * eta
            * forward_error_reference(
                icm,
                td["observation"].double().numpy(),
                td["action"].double().numpy(),
                td["next", "observation"].double().numpy(),
            )
            for td in flat.unbind(0)
        ]
    ).reshape(data.shape)


class LinearWorld:
    """s' = A s + B a, fixed random A and B: what ICM's forward model can learn."""

    def __init__(self, obs_dim=3, act_dim=2, seed=0):
        gen = torch.Generator().manual_seed(seed)
        self.a = 0.5 * torch.randn(obs_dim, obs_dim, generator=gen)
        self.b = torch.randn(act_dim, obs_dim, generator=gen)
        self.gen = gen
        self.obs_dim, self.act_dim = obs_dim, act_dim

    def batch(self, n):
        s = torch.randn(n, self.obs_dim, generator=self.gen)
        a = torch.rand(n, self.act_dim, generator=self.gen) * 2 - 1
        s2 = s @ self.a + a @ self.b
        return TensorDict(
            observation=s,
            action=a,
            next=TensorDict(observation=s2, batch_size=[n]),
            batch_size=[n],
        )


class TestICMTransform:
    def test_reward_is_the_forward_error(self):
        torch.manual_seed(0)
        icm = ICMModule(3, 2, feature_dim=6, hidden=16)
        env = TransformedEnv(DriftEnv(max_steps=6), ICMTransform(icm, eta=0.7))
        check_env_specs(env)
        data = env.rollout(14, break_when_any_done=False)
        expected = rollout_reference(icm, data, 0.7)
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        assert (expected > 1e-3).all()
        np.testing.assert_allclose(got, expected, rtol=1e-5)

    def test_serial_env_and_discrete_one_hot_actions(self):
        torch.manual_seed(1)
        icm = ICMModule(2, 3, discrete=True, feature_dim=4, hidden=8)
        fns = [functools.partial(GymEnv, "MountainCar-v0") for _ in range(2)]
        env = TransformedEnv(SerialEnv(2, fns), ICMTransform(icm))
        check_env_specs(env)
        data = env.rollout(6)
        assert data["action"].shape == (2, 6, 3)  # one-hot
        expected = rollout_reference(icm, data, 1.0)
        got = data["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-8)

    def test_forward_on_a_trajectory_batch(self):
        torch.manual_seed(2)
        icm = ICMModule(3, 2, feature_dim=4, hidden=8)
        env = TransformedEnv(DriftEnv(max_steps=50), ICMTransform(icm))
        data = env.rollout(5)
        out = ICMTransform(icm)(data.exclude(("next", "intrinsic_reward")))
        torch.testing.assert_close(
            out["next", "intrinsic_reward"], data["next", "intrinsic_reward"]
        )

    def test_replace_reward_keeps_the_env_reward(self):
        icm = ICMModule(3, 2, feature_dim=4, hidden=8)
        env = TransformedEnv(
            DriftEnv(max_steps=9), ICMTransform(icm, replace_reward=True)
        )
        check_env_specs(env)
        data = env.rollout(5)
        torch.testing.assert_close(
            data["next", "reward"], data["next", "intrinsic_reward"]
        )
        torch.testing.assert_close(
            data["next", "extrinsic_reward"],
            -data["next", "observation"].norm(dim=-1, keepdim=True),
        )

    def test_non_finite_action_names_the_key(self):
        icm = ICMModule(3, 2, feature_dim=4, hidden=8)
        transform = ICMTransform(icm)
        root = TensorDict(
            observation=torch.randn(3), action=torch.tensor([0.1, float("inf")])
        )
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        with pytest.raises(ValueError, match="non-finite.*action 'action'"):
            transform._step(root, nxt)

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            ({"eta": 0.0}, ValueError, "eta must be finite and > 0"),
            ({"eta": float("inf")}, ValueError, "eta must be finite and > 0"),
            ({"icm": "not a module"}, TypeError, "icm must be an ICMModule"),
        ],
    )
    def test_bad_config(self, kwargs, error, match):
        kwargs = {"icm": ICMModule(3, 2, feature_dim=4, hidden=8), **kwargs}
        with pytest.raises(error, match=match):
            ICMTransform(**kwargs)


class TestICMLoss:
    def test_losses_equal_the_formulas(self):
        torch.manual_seed(3)
        icm = ICMModule(3, 2, feature_dim=5, hidden=8)
        batch = LinearWorld().batch(6)
        losses = ICMLoss(icm, beta=0.3)(batch)
        forward = np.mean(
            [
                0.5
                * forward_error_reference(
                    icm,
                    td["observation"].double().numpy(),
                    td["action"].double().numpy(),
                    td["next", "observation"].double().numpy(),
                )
                for td in batch.unbind(0)
            ]
        )
        inverse = []
        for td in batch.unbind(0):
            phi = mlp_reference(icm.encoder, td["observation"].double().numpy())
            phi2 = mlp_reference(
                icm.encoder, td["next", "observation"].double().numpy()
            )
            out = mlp_reference(icm.inverse_model, np.concatenate([phi, phi2]))
            inverse.append(np.mean((out - td["action"].double().numpy()) ** 2))
        losses = losses.detach()
        assert float(losses["loss_icm_forward"]) == pytest.approx(
            0.3 * forward, rel=1e-5
        )
        assert float(losses["loss_icm_inverse"]) == pytest.approx(
            0.7 * np.mean(inverse), rel=1e-5
        )

    def test_the_forward_loss_trains_the_encoder_on_both_states(self):
        # the paper's code: no stop-gradient on phi(s'); the encoder's gradient
        # is that of the plain expression through both encodings
        torch.manual_seed(6)
        icm = ICMModule(3, 2, feature_dim=5, hidden=8)
        batch = LinearWorld().batch(6)
        ICMLoss(icm, beta=0.5)(batch)["loss_icm_forward"].backward()
        got = [p.grad.clone() for p in icm.encoder.parameters()]
        icm.zero_grad()
        phi = icm.encoder(batch["observation"])
        phi2 = icm.encoder(batch["next", "observation"])
        pred = icm.forward_model(torch.cat([phi, batch["action"]], -1))
        (0.5 * 0.5 * (pred - phi2).square().sum(-1).mean()).backward()
        for g, p in zip(got, icm.encoder.parameters(), strict=True):
            assert p.grad.abs().max() > 1e-6
            torch.testing.assert_close(g, p.grad)

    def test_discrete_inverse_loss_is_the_cross_entropy(self):
        torch.manual_seed(4)
        icm = ICMModule(2, 3, discrete=True, feature_dim=4, hidden=8)
        s, s2 = torch.randn(5, 2), torch.randn(5, 2)
        taken = torch.tensor([0, 2, 1, 1, 0])
        batch = TensorDict(
            observation=s,
            action=torch.nn.functional.one_hot(taken, 3),
            next=TensorDict(observation=s2, batch_size=[5]),
            batch_size=[5],
        )
        got = float(ICMLoss(icm, beta=0.2)(batch)["loss_icm_inverse"])
        nll = []
        for i in range(5):
            phi = mlp_reference(icm.encoder, s[i].double().numpy())
            phi2 = mlp_reference(icm.encoder, s2[i].double().numpy())
            logits = mlp_reference(icm.inverse_model, np.concatenate([phi, phi2]))
            log_p = logits - np.log(np.exp(logits - logits.max()).sum()) - logits.max()
            nll.append(-log_p[taken[i]])
        assert got == pytest.approx(0.8 * np.mean(nll), rel=1e-5)

    def test_training_lowers_the_transforms_reward_on_its_world(self):
        torch.manual_seed(5)
        world = LinearWorld(seed=1)
        icm = ICMModule(3, 2, feature_dim=8, hidden=32)
        transform = ICMTransform(icm)
        loss = ICMLoss(icm)
        optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
        probe = world.batch(64)

        def mean_reward():
            return float(
                transform(probe.clone().unsqueeze(-1))[
                    "next", "intrinsic_reward"
                ].mean()
            )

        before = mean_reward()
        for _ in range(150):
            losses = loss(world.batch(64))
            optim.zero_grad()
            (losses["loss_icm_forward"] + losses["loss_icm_inverse"]).backward()
            optim.step()
        assert mean_reward() < 0.2 * before

    def test_bad_beta(self):
        with pytest.raises(ValueError, match="beta must be in \\(0, 1\\)"):
            ICMLoss(ICMModule(3, 2), beta=1.0)
