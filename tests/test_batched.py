"""The batched trajectory path and MaxCondDivPostProc."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import ccsd_reference, window_rewards
from tensordict import TensorDict
from test_incremental import random_rollout
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_maxconddiv import MaxCondDivPostProc, MaxCondDivTransform
from torchrl_maxconddiv.batched import masked_ccsd, trajectory_ccsd

# ------------------------------------------------- log-domain float64 reference
# tests/reference.py sums kernels directly, which underflows for windows whose
# halves are far apart (a 50-sigma jump, sigma = 0.1 on the maze's integer
# cells). The same formula, log S_f + log S_c - log X_fc - log X_cf, with every
# sum taken by logsumexp (plain numpy, nothing from the package); checked
# against tests/reference.py where that one does not underflow.


def _lse(values: np.ndarray) -> np.ndarray:
    """log sum exp over the last axis."""
    top = values.max(-1, keepdims=True)
    return (top + np.log(np.exp(values - top).sum(-1, keepdims=True)))[..., 0]


def _log_gram(a: np.ndarray, b: np.ndarray, sigma: float) -> np.ndarray:
    """log of the Gaussian Gram matrix, from exact differences (no expansion)."""
    return -(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)) / (2.0 * sigma**2)


def _log_ccsd_blocks(log_k, log_kl, f: slice, c: slice) -> float:
    """The CCSD of the samples ``f`` (former) and ``c`` (current), from the log
    Gram matrices of x (``log_k``) and of (x, y) (``log_kl``) over all samples."""
    a_ff, a_fc = _lse(log_k[f, f]), _lse(log_k[f, c])  # log row sums, rows in f
    a_cc, a_cf = _lse(log_k[c, c]), _lse(log_k[c, f])
    b_ff, b_fc = _lse(log_kl[f, f]), _lse(log_kl[f, c])
    b_cc, b_cf = _lse(log_kl[c, c]), _lse(log_kl[c, f])
    log_s_f, log_s_c = _lse(b_ff - 2 * a_ff), _lse(b_cc - 2 * a_cc)
    log_x_fc, log_x_cf = _lse(b_fc - a_ff - a_fc), _lse(b_cf - a_cc - a_cf)
    return float(log_s_f + log_s_c - log_x_fc - log_x_cf)


def log_ccsd_reference(xf, yf, xc, yc, sigma, sigma_y=None) -> float:
    """``reference.ccsd_reference`` in the log domain."""
    sigma_y = sigma if sigma_y is None else sigma_y
    x = np.concatenate([np.asarray(xf, np.float64), np.asarray(xc, np.float64)])
    y = np.concatenate([np.asarray(yf, np.float64), np.asarray(yc, np.float64)])
    log_k = _log_gram(x, x, sigma)
    log_kl = log_k + _log_gram(y, y, sigma_y)
    n_f = len(xf)
    return _log_ccsd_blocks(log_k, log_kl, slice(0, n_f), slice(n_f, len(x)))


def log_window_rewards(obs, action, next_obs, done, tau, sigma, sigma_y=None):
    """``reference.window_rewards`` (one env's ``[T, ...]`` trajectory) in the log
    domain: window of the episode's last <= 2 tau transitions, former = the
    oldest n // 2, 0 while n < 2, emptied after a done step."""
    sigma_y = sigma if sigma_y is None else sigma_y
    t_len = len(obs)

    def flat(v):
        return np.asarray(v, dtype=np.float64).reshape(t_len, -1)

    x = np.concatenate([flat(obs), flat(action)], 1)
    log_k = _log_gram(x, x, sigma)  # [T, T]: each window is a block of it
    log_kl = log_k + _log_gram(flat(next_obs), flat(next_obs), sigma_y)
    rewards, start = np.zeros(t_len), 0
    for t in range(t_len):
        first = max(start, t + 1 - 2 * tau)
        n = t + 1 - first
        if n >= 2:
            f, c = slice(first, first + n // 2), slice(first + n // 2, t + 1)
            rewards[t] = _log_ccsd_blocks(log_k, log_kl, f, c)
        if np.asarray(done[t]).any():
            start = t + 1
    return rewards


def reference_rewards(data: TensorDict, tau, sigma, sigma_y=None):
    """tests/reference.py's reward of every step of ``data`` ``[..., T]`` (one row
    per env, last dim = time, each row from the start of an episode)."""
    rows = data.reshape(-1, data.shape[-1]).unbind(0)
    out = [
        window_rewards(
            row["observation"].numpy(),
            row["action"].numpy(),
            row["next", "observation"].numpy(),
            row["next", "done"].numpy(),
            tau,
            sigma,
            sigma_y,
        )
        for row in rows
    ]
    return torch.from_numpy(np.stack(out)).reshape(data.shape)


class TestLogDomainReference:
    @settings(max_examples=40, deadline=None)
    @given(
        n_f=st.integers(1, 6),
        n_c=st.integers(1, 6),
        sigma=st.floats(0.5, 3.0),
        sigma_y=st.floats(0.5, 3.0),
        seed=st.integers(0, 2**16),
    )
    def test_equals_the_plain_reference(self, n_f, n_c, sigma, sigma_y, seed):
        """Where the plain sums do not underflow, both give the same number."""
        rng = np.random.default_rng(seed)
        xf, xc = rng.normal(size=(n_f, 3)), rng.normal(size=(n_c, 3))
        yf, yc = rng.normal(size=(n_f, 2)), rng.normal(size=(n_c, 2))
        expected = ccsd_reference(xf, yf, xc, yc, sigma, sigma_y)
        got = log_ccsd_reference(xf, yf, xc, yc, sigma, sigma_y)
        assert got == pytest.approx(expected, rel=1e-12, abs=1e-12)

    def test_window_rewards_equal_the_plain_reference(self):
        z, done = random_rollout(1, 40, 3, 2, seed=4, p_done=0.1, p_jump=0.0)
        z, done = z[0].numpy(), done[0].numpy()
        args = (z[:, :3], z[:, 3:5], z[:, 5:], done, 3, 0.9, 1.3)
        expected = window_rewards(*args)
        assert done.sum() >= 2 and (np.abs(expected) > 0.1).sum() > 20
        np.testing.assert_allclose(log_window_rewards(*args), expected, rtol=1e-12)

    @pytest.mark.parametrize("distance", [1.0, 100.0])
    def test_two_samples_far_apart(self, distance):
        """One sample per half: S_f = S_c = 1 and X_fc = X_cf = L(y_f, y_c), so the
        CCSD is |y_f - y_c|^2 / sigma_y^2 at any distance, where the plain sums
        underflow (distance 100)."""
        xf, xc = np.array([[0.0, 1.0]]), np.array([[distance, -distance]])
        yf, yc = np.array([[0.5]]), np.array([[0.5 + distance]])
        got = log_ccsd_reference(xf, yf, xc, yc, 0.7, 1.3)
        assert got == pytest.approx(distance**2 / 1.3**2, rel=1e-12)
        if distance > 10:
            with (
                np.errstate(all="ignore"),
                pytest.raises(AssertionError, match="underflow"),
            ):
                ccsd_reference(xf, yf, xc, yc, 0.7, 1.3)


class TestMaskedCCSD:
    @settings(max_examples=30, deadline=None)
    @given(
        width=st.integers(2, 10),
        seed=st.integers(0, 2**16),
        data=st.data(),
    )
    def test_equals_ccsd_on_the_selected_samples(self, width, seed, data):
        labels = data.draw(
            st.lists(st.sampled_from([0, 1, 2]), min_size=width, max_size=width)
        )
        labels = torch.tensor(labels)
        former, current = labels == 1, labels == 2
        gen = torch.Generator().manual_seed(seed)
        x = torch.randn(width, 3, generator=gen, dtype=torch.float64)
        y = torch.randn(width, 2, generator=gen, dtype=torch.float64)
        got = masked_ccsd(x, y, former, current, 0.8, 1.3)
        if former.any() and current.any():
            expected = ccsd_reference(
                x[former], y[former], x[current], y[current], 0.8, 1.3
            )
            assert float(got) == pytest.approx(expected, rel=1e-9, abs=1e-12)
        else:
            assert got == 0


class TestTrajectoryCCSD:
    @pytest.mark.parametrize("splits", [[150], [1, 149], [40, 60, 50], [7] * 21 + [3]])
    def test_batches_with_carry_equal_the_reference(self, splits):
        """Split into batches with the carry: the reference of the whole rows
        (tau = 4, sigma on x and sigma_y on y, episode ends, 50-sigma jumps)."""
        z, done = random_rollout(3, sum(splits), 3, 2, seed=len(splits), p_done=0.05)
        expected = torch.from_numpy(
            np.stack(
                [
                    log_window_rewards(
                        z[b, :, :3], z[b, :, 3:5], z[b, :, 5:], done[b], 4, 0.9, 1.3
                    )
                    for b in range(3)
                ]
            )
        )
        assert done.sum() >= 10 and (expected.abs() > 0.1).float().mean() > 0.6
        out, carry, start = [], None, 0
        for size in splits:
            r, carry = trajectory_ccsd(
                z[:, start : start + size],
                done[:, start : start + size],
                5,
                4,
                0.9,
                1.3,
                carry=carry,
                max_windows=17,
            )
            out.append(r)
            start += size
        torch.testing.assert_close(torch.cat(out, 1), expected, rtol=1e-9, atol=1e-9)

    # float32 logs of kernels ~1e4 far apart: ~1e-3 absolute (measured 1.3e-3
    # at most); a sigma 3e-4 off moves the large rewards by ~4.
    @pytest.mark.parametrize(
        "dtype, rtol, atol",
        [(torch.float64, 1e-9, 1e-8), (torch.float32, 1e-5, 5e-3)],
    )
    def test_far_apart_windows_equal_the_log_domain_reference(self, dtype, rtol, atol):
        """Windows with 50-sigma jumps (plain sums underflow) against the
        log-domain reference."""
        z, done = random_rollout(2, 120, 3, 2, seed=9, p_jump=0.1)
        z = z.to(dtype)
        got, _ = trajectory_ccsd(z, done, 5, 5, 1.0)
        zz = z.double()
        expected = torch.from_numpy(
            np.stack(
                [
                    log_window_rewards(
                        zz[b, :, :3], zz[b, :, 3:5], zz[b, :, 5:], done[b], 5, 1.0
                    )
                    for b in range(2)
                ]
            )
        )
        assert (expected.abs() > 1000).sum() > 10  # far apart, well beyond float32
        assert (expected[:, 1:].abs() > 0.1).float().mean() > 0.5
        torch.testing.assert_close(got.double(), expected, rtol=rtol, atol=atol)


def make_env(seed, max_steps):
    return DriftEnv(max_steps=max_steps, seed=seed)


PATHS = ["batched", "incremental"]
# The batched path computes in the observations' float32 (measured <= 4e-7 off
# the float64 reference here), the incremental one in float64; a sigma of 1.5005
# instead of 1.5 moves these rewards by >= 6e-4.
RTOL, ATOL = 1e-5, 1e-6


class TestMaxCondDivPostProc:
    @pytest.mark.parametrize("path", PATHS)
    def test_collector_postproc_equals_env_side_transform(self, path):
        """Same data: rewards written at each step vs computed per batch, both
        equal to the float64 reference of each env's whole stream (the windows
        carried across the three batches, episodes of 5, 9 and 14 steps)."""
        fns = [functools.partial(make_env, i, k) for i, k in enumerate((5, 9, 14))]
        env = TransformedEnv(SerialEnv(3, fns), MaxCondDivTransform(3, 1.5))
        env.set_seed(0)
        postproc = MaxCondDivPostProc(3, 1.5, out_key="postproc_reward", path=path)
        collector = Collector(env, None, frames_per_batch=60, total_frames=180)
        batches = [postproc(batch.clone()) for batch in collector]
        collector.shutdown()
        assert [b.shape for b in batches] == [torch.Size([3, 20])] * 3
        data = torch.cat(batches, 1)
        expected = reference_rewards(data, 3, 1.5)
        assert (expected.abs() > 0.05).float().mean() > 0.6  # not a zero reward
        for key in ("postproc_reward", "intrinsic_reward"):
            got = data["next", key].squeeze(-1).double()
            torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)
        carried = (
            postproc.carry_state["length"]
            if path == "batched"
            else postproc.window_state["length"]
        )
        assert carried.shape == (3,) and carried.any()

    @pytest.mark.parametrize("path", PATHS)
    @pytest.mark.parametrize("layout", ["single", "serial"])
    def test_in_a_collector(self, layout, path):
        """As a collector's postproc: every batch (``[T]`` for an env without
        batch dims, ``[B, T]`` for a SerialEnv) gets the reference rewards of
        each env's stream, the window carried from one batch to the next."""
        if layout == "single":  # episodes 0-8, 9-17, 18-26: one spans the batches
            env, frames, shape = DriftEnv(max_steps=9), 20, (20,)
        else:  # episodes of 5 and 7 steps, both running at t = 12
            fns = [functools.partial(make_env, i, k) for i, k in enumerate((5, 7))]
            env, frames, shape = SerialEnv(2, fns), 24, (2, 12)
        env.set_seed(0)
        postproc = MaxCondDivPostProc(3, 1.5, path=path)
        collector = Collector(
            env,
            None,
            frames_per_batch=frames,
            total_frames=2 * frames,
            postproc=postproc,
        )
        batches = list(collector)
        collector.shutdown()
        assert [b.shape for b in batches] == [torch.Size(shape)] * 2
        assert batches[0]["next", "intrinsic_reward"].shape == (*shape, 1)
        data = torch.cat(batches, -1)
        expected = reference_rewards(data, 3, 1.5)
        assert (expected.abs() > 0.05).float().mean() > 0.6  # not a zero reward
        got = data["next", "intrinsic_reward"].squeeze(-1).double()
        torch.testing.assert_close(got, expected, rtol=RTOL, atol=ATOL)

    @pytest.mark.parametrize("path", PATHS)
    def test_state_dict_carries_and_mismatch_errors(self, path):
        z, done = random_rollout(2, 30, 3, 2, seed=2, p_done=0.0)

        def as_td(z, done):
            return TensorDict(
                {
                    "observation": z[..., :3].float(),
                    "action": z[..., 3:5].float(),
                    "next": {
                        "observation": z[..., 5:].float(),
                        "done": done[..., None],
                    },
                },
                batch_size=z.shape[:2],
            )

        a = MaxCondDivPostProc(3, 1.0, path=path)
        a(as_td(z[:, :20], done[:, :20]))
        b = MaxCondDivPostProc(3, 1.0, path=path)
        b.load_state_dict(a.state_dict())
        ra = a(as_td(z[:, 20:], done[:, 20:]))["next", "intrinsic_reward"]
        rb = b(as_td(z[:, 20:], done[:, 20:]))["next", "intrinsic_reward"]
        torch.testing.assert_close(ra, rb)
        if path == "batched":
            assert a.carry_state["length"].tolist() == [5, 5]  # 2 tau - 1 kept per env
        else:
            assert a.window_state["length"].tolist() == [6, 6]  # the full windows
        # both paths give the env-side rewards: the same numbers
        other = MaxCondDivPostProc(3, 1.0, path=PATHS[path == "batched"])
        other(as_td(z[:, :20], done[:, :20]))
        r_other = other(as_td(z[:, 20:], done[:, 20:]))["next", "intrinsic_reward"]
        torch.testing.assert_close(ra, r_other, rtol=1e-5, atol=1e-6)
        # and the reference of the whole 30 steps, windows carried over step 20
        whole = as_td(z, done)
        expected = reference_rewards(whole, 3, 1.0)[:, 20:, None].float()
        assert (expected.abs() > 0.05).all()
        torch.testing.assert_close(ra, expected, rtol=RTOL, atol=ATOL)
        with pytest.raises(RuntimeError, match="reset_carry"):
            a(as_td(z[:1, :5], done[:1, :5]))
        a.reset_carry()
        fresh = a(as_td(z[:1, :5], done[:1, :5]))["next", "intrinsic_reward"]
        expected = reference_rewards(as_td(z[:1, :5], done[:1, :5]), 3, 1.0)
        torch.testing.assert_close(
            fresh, expected[..., None].float(), rtol=RTOL, atol=ATOL
        )

    def test_joint_is_refused(self):
        with pytest.raises(ValueError, match="divergence='conditional'"):
            MaxCondDivPostProc(3, divergence="joint")

    def test_bad_path(self):
        with pytest.raises(ValueError, match="path must be .*'fast'"):
            MaxCondDivPostProc(3, path="fast")
