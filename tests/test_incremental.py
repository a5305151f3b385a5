"""The incremental sliding-window CCSD against the exact estimator."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_maxconddiv import ccsd
from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv.batched import trajectory_ccsd


def random_rollout(n_envs, steps, ds, da, *, seed, p_done=0.03, p_jump=0.01, scale=1.0):
    """Random-walk transitions with episode ends and 50-sigma jumps."""
    gen = torch.Generator().manual_seed(seed)
    s = torch.randn(n_envs, ds, generator=gen, dtype=torch.float64)
    zs, dones = [], []
    for _ in range(steps):
        a = torch.randn(n_envs, da, generator=gen, dtype=torch.float64)
        s_next = s + 0.5 * scale * torch.randn(
            n_envs, ds, generator=gen, dtype=torch.float64
        )
        jump = torch.rand(n_envs, 1, generator=gen) < p_jump
        s_next = s_next + jump * 50.0 * scale
        zs.append(torch.cat([s, a, s_next], -1))
        done = torch.rand(n_envs, generator=gen) < p_done
        dones.append(done)
        fresh = torch.randn(n_envs, ds, generator=gen, dtype=torch.float64)
        s = torch.where(done[:, None], fresh, s_next)
    return torch.stack(zs, 1), torch.stack(dones, 1)


def exact_rewards(z, done, x_dim, width, sigma, sigma_y):
    """Per step, ccsd of the window rebuilt from the raw sequence (plain loop)."""
    n_envs, steps, _ = z.shape
    out = torch.zeros(n_envs, steps, dtype=torch.float64)
    for b in range(n_envs):
        window = []
        for t in range(steps):
            window = (window + [z[b, t]])[-width:]
            if len(window) >= 2:
                w = torch.stack(window)
                h = len(window) // 2
                out[b, t] = ccsd(
                    w[:h, :x_dim],
                    w[:h, x_dim:],
                    w[h:, :x_dim],
                    w[h:, x_dim:],
                    sigma,
                    sigma_y=sigma_y,
                )
            if done[b, t]:
                window = []
    return out


def incremental_rewards(z, done, x_dim, width, sigma, sigma_y, **kwargs):
    state = inc.init_state(z.shape[0], width, z.shape[-1])
    rewards = []
    for t in range(z.shape[1]):
        state, r = inc.step(state, z[:, t], x_dim, sigma, sigma_y, **kwargs)
        state = inc.end_episodes(state, done[:, t])
        rewards.append(r)
    return torch.stack(rewards, 1)


class TestIncremental:
    @pytest.mark.parametrize(
        "n_envs, width, ds, da, sigma, sigma_y",
        [(3, 8, 3, 2, 1.0, 1.0), (2, 20, 2, 1, 0.5, 2.0), (4, 7, 5, 3, 2.0, 0.7)],
    )
    def test_matches_exact_with_resets_and_far_jumps(
        self, n_envs, width, ds, da, sigma, sigma_y
    ):
        z, done = random_rollout(
            n_envs, 250, ds, da, seed=width, scale=sigma, p_done=0.05, p_jump=0.03
        )
        x_dim = ds + da
        expected = exact_rewards(z, done, x_dim, width, sigma, sigma_y)
        got = incremental_rewards(z, done, x_dim, width, sigma, sigma_y)
        assert done.sum() > 5 and (expected.abs() > 100).any()  # resets, far halves
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    def test_refresh_is_what_keeps_it_exact(self):
        z, done = random_rollout(2, 200, 3, 2, seed=1, p_jump=0.05)
        expected = exact_rewards(z, done, 5, 10, 1.0, 1.0)
        good = incremental_rewards(z, done, 5, 10, 1.0, 1.0)
        bad = incremental_rewards(z, done, 5, 10, 1.0, 1.0, rtol=float("inf"))
        torch.testing.assert_close(good, expected, rtol=1e-6, atol=1e-9)
        close = torch.isclose(bad, expected, rtol=1e-4, atol=1e-6)
        assert not close.all()  # without refreshes, cancellation breaks it

    def test_float32_inputs_accumulate_in_float64(self):
        z, done = random_rollout(2, 120, 3, 2, seed=3)
        z32 = z.float()
        expected = exact_rewards(z32.double(), done, 5, 12, 1.0, 1.0)
        got = incremental_rewards(z32, done, 5, 12, 1.0, 1.0)
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    @settings(max_examples=25, deadline=None)
    @given(
        width=st.integers(2, 9),
        n_envs=st.integers(1, 3),
        steps=st.integers(1, 40),
        p_done=st.floats(0.0, 0.5),
        seed=st.integers(0, 2**16),
    )
    def test_property_matches_exact(self, width, n_envs, steps, p_done, seed):
        z, done = random_rollout(n_envs, steps, 2, 1, seed=seed, p_done=p_done)
        expected = exact_rewards(z, done, 3, width, 1.0, 1.0)
        got = incremental_rewards(z, done, 3, width, 1.0, 1.0)
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    def test_step_mask_leaves_other_envs_untouched(self):
        z, _ = random_rollout(2, 6, 3, 2, seed=4)
        state = inc.init_state(2, 4, z.shape[-1])
        for t in range(5):
            state, _ = inc.step(state, z[:, t], 5, 1.0, 1.0)
        mask = torch.tensor([True, False])
        new, reward = inc.step(state, z[:, 5], 5, 1.0, 1.0, step_mask=mask)
        assert reward[1] == 0 and reward[0] != 0
        for before, after in zip(state, new, strict=True):
            torch.testing.assert_close(after[1], before[1])
        assert new.start[0] != state.start[0]  # env 0 slid

    def test_state_memory_is_linear_in_window(self):
        for width in (50, 400):
            state = inc.init_state(3, width, 40)
            per_env = sum(t.numel() for t in state) / 3
            assert per_env == width * 40 + 14 * width + 40 + 2

    @pytest.mark.slow
    def test_100k_env_steps_with_resets(self):
        """Over 5 envs x 20k steps, within relative 1e-4 of the exact estimator.

        The exact reference here is the batched masked estimator, itself tested
        against the exact per-step path; it evaluates all 100k windows at once.
        ``benchmarks/validate_incremental.py`` runs 100k steps per env.
        """
        z, done = random_rollout(5, 20_000, 2, 1, seed=5, p_done=0.002)
        x_dim, width = 3, 16
        got = incremental_rewards(z, done, x_dim, width, 1.0, 1.0)
        expected, _ = trajectory_ccsd(z, done, x_dim, width // 2, 1.0, max_windows=4096)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-8)

    def test_device(self, device):
        z, done = random_rollout(2, 60, 3, 2, seed=6)
        expected = exact_rewards(z, done, 5, 8, 1.0, 1.0)
        got = incremental_rewards(z.to(device), done.to(device), 5, 8, 1.0, 1.0)
        assert got.device.type == device
        torch.testing.assert_close(got.cpu(), expected, rtol=1e-6, atol=1e-9)
