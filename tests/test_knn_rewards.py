"""RE3Transform and RISETransform against a plain float64 loop over the rollout."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv.knn_rewards import RE3Transform, RISETransform

LENGTHS = (5, 8, 13)


def encoder_weights(transform):
    """The encoder's weights as float64 numpy arrays (the reference's own maths)."""
    first, last = transform.encoder[0], transform.encoder[2]
    return [
        t.detach().double().numpy()
        for t in (first.weight, first.bias, last.weight, last.bias)
    ]


def knn_reward_reference(next_obs, weights, k, memory_size, reward):
    """One env's rewards by a plain loop: embed s_{t+1}, k-th nearest of the
    last ``memory_size`` embeddings (0 with fewer than k), then remember it."""
    w1, b1, w2, b2 = weights
    memory, out = [], []
    for s in np.asarray(next_obs, dtype=np.float64).reshape(len(next_obs), -1):
        e = w2 @ np.maximum(w1 @ s + b1, 0.0) + b2
        dists = sorted(math.dist(e, m) for m in memory)
        out.append(reward(dists[k - 1]) if len(dists) >= k else 0.0)
        memory = (memory + [e])[-memory_size:]
    return np.array(out)


RE3 = math.log1p


def rise(alpha):
    return lambda d: d ** (1 - alpha)


def assert_matches(data, transform, reward, key="intrinsic_reward"):
    data = data.reshape(-1, data.shape[-1])
    weights = encoder_weights(transform)
    for row in data.unbind(0):
        expected = knn_reward_reference(
            row["next", "observation"].numpy(),
            weights,
            transform.k,
            transform.memory_size,
            reward,
        )
        got = row["next", key].squeeze(-1).double().numpy()
        assert (np.abs(expected) > 1e-2).mean() > 0.5, "test data too degenerate"
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


class TestRE3Transform:
    def test_single_env_matches_reference_across_episodes(self):
        transform = RE3Transform(k=2, memory_size=6, latent_dim=8, hidden=16)
        env = TransformedEnv(DriftEnv(max_steps=5), transform)
        check_env_specs(env)
        transform.reset_memory()  # the check's rollout filled it
        env.set_seed(0)
        data = env.rollout(23, break_when_any_done=False)
        assert data["next", "done"].sum() == 4  # the memory outlives episodes
        assert_matches(data, transform, RE3)

    def test_serial_env_each_env_its_own_memory(self):
        fns = [
            functools.partial(DriftEnv, max_steps=k, seed=i)
            for i, k in enumerate(LENGTHS)
        ]
        transform = RE3Transform(k=3, memory_size=10, latent_dim=8, hidden=16)
        env = TransformedEnv(SerialEnv(3, fns), transform)
        check_env_specs(env)
        transform.reset_memory()
        env.set_seed(1)
        data = env.rollout(30, break_when_any_done=False)
        assert transform._memory_len.tolist() == [10, 10, 10]
        assert_matches(data, transform, RE3)
        # a partial reset keeps every memory (state entropy is not per episode)
        td = env.reset()
        td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
        assert transform._memory_len.tolist() == [10, 10, 10]

    def test_forward_equals_the_env_side_transform(self):
        transform = RE3Transform(k=2, memory_size=5, latent_dim=8, hidden=16)
        env = TransformedEnv(DriftEnv(max_steps=50), transform)
        data = env.rollout(15)
        fresh = RE3Transform(k=2, memory_size=5, latent_dim=8, hidden=16)
        out = fresh(data.exclude(("next", "intrinsic_reward")).unsqueeze(0))
        torch.testing.assert_close(
            out["next", "intrinsic_reward"][0], data["next", "intrinsic_reward"]
        )

    def test_reward_modes(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), RE3Transform(2, replace_reward=True, latent_dim=8)
        )
        check_env_specs(env)
        data = env.rollout(12, break_when_any_done=False)
        torch.testing.assert_close(
            data["next", "reward"], data["next", "intrinsic_reward"]
        )
        # the env's reward, -|s'|, kept under extrinsic_reward
        torch.testing.assert_close(
            data["next", "extrinsic_reward"],
            -data["next", "observation"].norm(dim=-1, keepdim=True),
        )
        mixed = TransformedEnv(
            DriftEnv(max_steps=9), RE3Transform(2, beta=0.25, latent_dim=8)
        )
        data = mixed.rollout(12, break_when_any_done=False)
        torch.testing.assert_close(
            data["next", "reward"],
            -data["next", "observation"].norm(dim=-1, keepdim=True)
            + 0.25 * data["next", "intrinsic_reward"],
        )
        assert (data["next", "intrinsic_reward"][3:] > 0.05).all()

    def test_state_dict_round_trip(self):
        transform = RE3Transform(k=2, memory_size=6, latent_dim=8, hidden=16, seed=5)
        TransformedEnv(DriftEnv(max_steps=50), transform).rollout(8)
        restored = RE3Transform(k=2, memory_size=6, latent_dim=8, hidden=16, seed=0)
        restored.load_state_dict(transform.state_dict())
        torch.testing.assert_close(restored._memory, transform._memory)
        root = TensorDict(observation=torch.randn(3), action=torch.rand(2))
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        a = transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        b = restored._step(root.clone(), nxt.clone())["intrinsic_reward"]
        assert float(a.abs()) > 1e-2
        torch.testing.assert_close(a, b)

    def test_the_encoder_is_fixed_and_seeded(self):
        a = RE3Transform(2, latent_dim=8, seed=1)
        b = RE3Transform(2, latent_dim=8, seed=1)
        c = RE3Transform(2, latent_dim=8, seed=2)
        for t in (a, b, c):
            TransformedEnv(DriftEnv(max_steps=50), t).rollout(4)
        before = [w.copy() for w in encoder_weights(a)]
        np.testing.assert_array_equal(before[0], encoder_weights(b)[0])
        assert not np.allclose(before[0], encoder_weights(c)[0])
        assert not any(p.requires_grad for p in a.encoder.parameters())
        TransformedEnv(DriftEnv(max_steps=50), a).rollout(6)
        for w0, w1 in zip(before, encoder_weights(a), strict=True):
            np.testing.assert_array_equal(w0, w1)

    def test_non_finite_observation_names_the_key(self):
        transform = RE3Transform(2, latent_dim=8)
        env = TransformedEnv(DriftEnv(max_steps=20, nan_at=3), transform)
        td = env.reset()
        for _ in range(2):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        memory = transform._memory.clone()
        with pytest.raises(ValueError, match=r"non-finite.*\['observation'\]"):
            env.rand_step(td)
        assert transform._memory_len.item() == 2
        torch.testing.assert_close(transform._memory, memory)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"k": 0}, "k must be an integer >= 1"),
            ({"k": 2.0}, "k must be an integer >= 1"),
            ({"k": 5, "memory_size": 4}, "k \\(5\\) must be <= memory_size"),
            ({"latent_dim": 0}, "latent_dim must be"),
            ({"seed": -1}, "seed must be"),
            ({"beta": float("nan")}, "beta must be a finite"),
            ({"observation_keys": []}, "observation_keys must name"),
        ],
    )
    def test_bad_config(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            RE3Transform(**kwargs)

    def test_batch_size_mismatch(self):
        transform = RE3Transform(2, latent_dim=8)
        TransformedEnv(DriftEnv(max_steps=50), transform).rollout(3)
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), transform)
        with pytest.raises(RuntimeError, match="reset_memory"):
            env.rollout(2)
        transform.reset_memory()
        assert env.rollout(2)["next", "intrinsic_reward"].shape == (2, 2, 1)


class TestRISETransform:
    @pytest.mark.parametrize("alpha", [0.5, 0.2])
    def test_matches_reference(self, alpha):
        transform = RISETransform(
            k=2, alpha=alpha, memory_size=7, latent_dim=8, hidden=16
        )
        env = TransformedEnv(DriftEnv(max_steps=6), transform)
        env.set_seed(4)
        data = env.rollout(20, break_when_any_done=False)
        assert_matches(data, transform, rise(alpha))

    @pytest.mark.parametrize("alpha", [1.0, 0.0, float("inf")])
    def test_bad_alpha(self, alpha):
        with pytest.raises(ValueError, match="alpha must be finite"):
            RISETransform(alpha=alpha)
