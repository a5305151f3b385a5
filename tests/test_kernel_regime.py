"""The kernel's regime (issue 13, section 4): the share of non-negligible
kernel entries, as a pure function and as every kernel reward's run metric."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_maxconddiv.functional import kernel_share
from torchrl_maxconddiv.trainers.rewards import KernelRegime


def _share_reference(x: np.ndarray, sigma: float, threshold: float) -> float:
    """Off-diagonal pairs with exp(-|xi - xj|^2 / (2 sigma^2)) > threshold,
    by a plain double loop in float64."""
    n, hits = len(x), 0
    for i in range(n):
        for j in range(n):
            if i != j:
                k = math.exp(-float(np.sum((x[i] - x[j]) ** 2)) / (2 * sigma**2))
                hits += k > threshold
    return hits / (n * (n - 1))


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(2, 12),
    d=st.integers(1, 5),
    spread=st.floats(0.1, 5.0),
    sigma=st.floats(0.2, 3.0),
    threshold=st.sampled_from([1e-3, 0.1, 0.5]),
    seed=st.integers(0, 2**16),
)
def test_kernel_share_is_the_plain_count(n, d, spread, sigma, threshold, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=spread, size=(n, d))
    got = float(kernel_share(torch.from_numpy(x), sigma, threshold))
    assert got == pytest.approx(_share_reference(x, sigma, threshold), abs=1e-12)


def test_kernel_share_per_leading_index_and_its_limits():
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.normal(size=(3, 7, 2)))
    got = kernel_share(x, 1.0)
    assert got.shape == (3,)
    for b in range(3):
        assert float(got[b]) == pytest.approx(_share_reference(x[b].numpy(), 1.0, 1e-3))
    assert float(kernel_share(x, 1e-6).max()) == 0.0  # every sample isolated
    assert float(kernel_share(x, 1e6).min()) == 1.0  # none told apart
    with pytest.raises(ValueError, match="n >= 2"):
        kernel_share(x[:, :1], 1.0)
    with pytest.raises(ValueError, match="threshold"):
        kernel_share(x, 1.0, threshold=1.0)


def test_the_regime_is_the_mean_share_of_each_envs_last_window():
    rng = np.random.default_rng(5)
    n_envs, steps, width = 3, 20, 8
    obs = torch.from_numpy(rng.normal(scale=2.0, size=(n_envs, steps, 2)))
    act = torch.from_numpy(rng.uniform(-1, 1, size=(n_envs, steps, 1)))
    batch = TensorDict(observation=obs, action=act, batch_size=[n_envs, steps])
    regime = KernelRegime("observation", 0.7, width)
    share = regime(batch)
    x = np.concatenate([obs.numpy(), act.numpy()], -1)[:, -width:]
    expected = np.mean([_share_reference(x[b], 0.7, 1e-3) for b in range(n_envs)])
    assert share == pytest.approx(expected, abs=1e-12)
    assert 0.05 < share < 0.95  # a case that tells a wrong window apart
    regime(batch[:, :10])
    second = np.mean(
        [
            _share_reference(x_b, 0.7, 1e-3)
            for x_b in np.concatenate([obs.numpy(), act.numpy()], -1)[:, 2:10]
        ]
    )
    assert regime.mean == pytest.approx((expected + second) / 2, abs=1e-12)
    restored = KernelRegime("observation", 0.7, width)
    restored.load_state_dict(regime.state_dict())
    assert restored.mean == regime.mean


def test_a_maxconddiv_run_reports_its_kernel_share(tmp_path):
    from tests.test_trainers import tiny_dqn
    from torchrl_maxconddiv.trainers import RunFolder, train
    from torchrl_maxconddiv.trainers.logs import read_scalars

    metrics = train(tiny_dqn(), tmp_path / "run")
    steps, shares = read_scalars(RunFolder(tmp_path / "run"))["train/kernel_share"]
    assert len(shares) >= 2 and all(0.0 <= s <= 1.0 for s in shares)
    assert metrics["kernel_share"] == pytest.approx(float(np.mean(shares)), rel=1e-9)
    rnd = train(tiny_dqn(method="rnd"), tmp_path / "rnd")  # not a kernel reward
    assert "kernel_share" not in rnd


@pytest.mark.parametrize("method", ["maxconddiv", "maxjdiv", "cmmd"])
def test_the_regime_sees_what_the_reward_sees(method):
    """Its sigma, its whole window 2 tau, its observation key (the scaled one
    with the paper PPO's ``reward_obs="scaled"``)."""
    from torchrl_maxconddiv.trainers import PPOConfig
    from torchrl_maxconddiv.trainers.rewards import make_reward
    from torchrl_maxconddiv.trainers.train_env import make_probe_env

    for reward_obs, key in (("raw", "observation"), ("scaled", "observation_scaled")):
        config = PPOConfig(method=method, tau=6, sigma=0.7, reward_obs=reward_obs)
        probe = make_probe_env(config)
        reward = make_reward(config, probe)
        probe.close()
        regime = reward.regime
        assert (regime.observation_key, regime.sigma, regime.width) == (key, 0.7, 12)
        assert reward.transform.observation_keys == [key]
