"""The incremental sliding-window CCSD against the exact estimator."""

from __future__ import annotations

import numpy as np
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


BACKENDS = ["torch", "cpu_kernel"]


@pytest.fixture(params=BACKENDS)
def backend(request):
    return request.param


class TestIncremental:
    @pytest.mark.parametrize(
        "n_envs, width, ds, da, sigma, sigma_y",
        [(3, 8, 3, 2, 1.0, 1.0), (2, 20, 2, 1, 0.5, 2.0), (4, 7, 5, 3, 2.0, 0.7)],
    )
    def test_matches_exact_with_resets_and_far_jumps(
        self, n_envs, width, ds, da, sigma, sigma_y, backend
    ):
        z, done = random_rollout(
            n_envs, 250, ds, da, seed=width, scale=sigma, p_done=0.05, p_jump=0.03
        )
        x_dim = ds + da
        expected = exact_rewards(z, done, x_dim, width, sigma, sigma_y)
        got = incremental_rewards(
            z, done, x_dim, width, sigma, sigma_y, backend=backend
        )
        assert done.sum() > 5 and (expected.abs() > 100).any()  # resets, far halves
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    def test_refresh_is_what_keeps_it_exact(self, backend):
        z, done = random_rollout(2, 200, 3, 2, seed=1, p_jump=0.05)
        expected = exact_rewards(z, done, 5, 10, 1.0, 1.0)
        good = incremental_rewards(z, done, 5, 10, 1.0, 1.0, backend=backend)
        bad = incremental_rewards(
            z, done, 5, 10, 1.0, 1.0, rtol=float("inf"), backend=backend
        )
        torch.testing.assert_close(good, expected, rtol=1e-6, atol=1e-9)
        close = torch.isclose(bad, expected, rtol=1e-4, atol=1e-6)
        assert not close.all()  # without refreshes, cancellation breaks it

    def test_float32_inputs_accumulate_in_float64(self, backend):
        z, done = random_rollout(2, 120, 3, 2, seed=3)
        z32 = z.float()
        expected = exact_rewards(z32.double(), done, 5, 12, 1.0, 1.0)
        got = incremental_rewards(z32, done, 5, 12, 1.0, 1.0, backend=backend)
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    @settings(max_examples=25, deadline=None)
    @given(
        width=st.integers(2, 9),
        n_envs=st.integers(1, 3),
        steps=st.integers(1, 40),
        p_done=st.floats(0.0, 0.5),
        scale=st.sampled_from([0.3, 1.0, 8.0]),
        backend=st.sampled_from(BACKENDS),
        seed=st.integers(0, 2**16),
    )
    def test_property_matches_exact(
        self, width, n_envs, steps, p_done, scale, backend, seed
    ):
        z, done = random_rollout(
            n_envs, steps, 2, 1, seed=seed, p_done=p_done, scale=scale
        )
        expected = exact_rewards(z, done, 3, width, 1.0, 1.0)
        got = incremental_rewards(z, done, 3, width, 1.0, 1.0, backend=backend)
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    def test_step_mask_leaves_other_envs_untouched(self, backend):
        z, _ = random_rollout(2, 6, 3, 2, seed=4)
        state = inc.init_state(2, 4, z.shape[-1])
        for t in range(5):
            state, _ = inc.step(state, z[:, t], 5, 1.0, 1.0, backend=backend)
        mask = torch.tensor([True, False])
        new, reward = inc.step(
            state, z[:, 5], 5, 1.0, 1.0, step_mask=mask, backend=backend
        )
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
    def test_100k_env_steps_with_resets(self, backend):
        """Over 5 envs x 20k steps, within relative 1e-4 of the exact estimator.

        The exact reference here is the batched masked estimator, itself tested
        against the exact per-step path; it evaluates all 100k windows at once.
        ``benchmarks/validate_incremental.py`` runs 100k steps per env.
        """
        z, done = random_rollout(5, 20_000, 2, 1, seed=5, p_done=0.002)
        x_dim, width = 3, 16
        got = incremental_rewards(z, done, x_dim, width, 1.0, 1.0, backend=backend)
        expected, _ = trajectory_ccsd(z, done, x_dim, width // 2, 1.0, max_windows=4096)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-8)

    def test_device(self, device):
        z, done = random_rollout(2, 60, 3, 2, seed=6)
        expected = exact_rewards(z, done, 5, 8, 1.0, 1.0)
        got = incremental_rewards(z.to(device), done.to(device), 5, 8, 1.0, 1.0)
        assert got.device.type == device
        torch.testing.assert_close(got.cpu(), expected, rtol=1e-6, atol=1e-9)


class TestCpuKernel:
    """What is particular to the compiled CPU step (the default on CPU)."""

    def test_auto_picks_the_kernel_on_cpu_float64(self, monkeypatch):
        from torchrl_maxconddiv import _cpu_kernel

        calls = []
        for name in ("step_and_end", "step_and_end_serial"):  # entries from Python
            original = getattr(_cpu_kernel, name)
            monkeypatch.setattr(
                _cpu_kernel,
                name,
                lambda *a, original=original: calls.append(1) or original(*a),
            )
        z, _ = random_rollout(1, 3, 2, 1, seed=0)
        state = inc.init_state(1, 4, z.shape[-1])
        inc.step(state, z[:, 0], 3, 1.0, 1.0)
        inc.step(state, z[:, 1], 3, 1.0, 1.0, backend="torch")
        inc.step(inc.init_state(1, 4, 5, dtype=torch.float32), z[:, 0], 3, 1.0, 1.0)
        assert calls == [1]  # float32 states take the torch path

    def test_longer_window_many_dims(self):
        # closer to the paper's MuJoCo shapes: 2 tau = 64, d = 9 + 7
        z, done = random_rollout(2, 400, 7, 2, seed=11, p_done=0.004, p_jump=0.01)
        expected = exact_rewards(z, done, 9, 64, 1.5, 0.8)
        got = incremental_rewards(z, done, 9, 64, 1.5, 0.8, backend="cpu_kernel")
        assert (expected.abs() > 100).any()
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)

    def test_parallel_chunks_equal_serial(self, monkeypatch):
        from torchrl_maxconddiv import _cpu_kernel

        z, done = random_rollout(5, 150, 3, 2, seed=12, p_done=0.03, p_jump=0.03)
        calls = []
        parallel_entry = _cpu_kernel.step_and_end
        monkeypatch.setattr(
            _cpu_kernel,
            "step_and_end",
            lambda *a: calls.append(a[-1]) or parallel_entry(*a),
        )
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            serial = incremental_rewards(z, done, 5, 12, 1.0, 1.0)
            assert calls == []
            torch.set_num_threads(2)
            monkeypatch.setattr(_cpu_kernel, "WORK_PER_THREAD", 1)  # any work
            parallel = incremental_rewards(z, done, 5, 12, 1.0, 1.0)
        finally:
            torch.set_num_threads(threads)
        assert calls and set(calls) == {2}  # two chunks ran
        assert torch.equal(serial, parallel)  # same arithmetic per env

    @pytest.mark.parametrize(
        "n_envs, width, dim, torch_threads, expected",
        [
            (4, 400, 8, 2, 1),  # a maze batch: too little work for a thread
            (64, 400, 40, 2, 2),  # 64 HalfCheetah envs: enough for two
            (64, 400, 40, 1, 1),  # the caller's torch setting caps it
            (1, 5000, 400, 2, 1),  # one env: one chunk, whatever the work
        ],
    )
    def test_threads_are_chosen_from_the_work(
        self, n_envs, width, dim, torch_threads, expected
    ):
        from torchrl_maxconddiv import _cpu_kernel

        stepper = inc.KernelStepper(inc.init_state(n_envs, width, dim))
        threads = torch.get_num_threads()
        torch.set_num_threads(torch_threads)
        try:
            chosen = stepper._threads()
        finally:
            torch.set_num_threads(threads)
        assert chosen == min(expected, _cpu_kernel.max_threads())

    def test_small_steps_start_no_numba_threads(self):
        # A 4-env batch steps in the calling thread (the serial twin), so the
        # parallel entry, which would start numba's threads, is never called.
        import subprocess
        import sys

        code = (
            "import torch, numba\n"
            "torch.set_num_threads(2)\n"
            "from torchrl_maxconddiv import incremental as inc\n"
            "s = inc.KernelStepper(inc.init_state(4, 40, 6))\n"
            "for _ in range(50):\n"
            "    s(torch.randn(4, 6, dtype=torch.float64), 3, 1.0, 1.0)\n"
            "try:\n"
            "    numba.threading_layer()\n"
            "    print('started')\n"
            "except ValueError:\n"
            "    print('none')\n"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        assert out.stdout.strip() == "none"

    def test_backends_continue_each_other(self):
        z, done = random_rollout(3, 200, 3, 2, seed=13, p_done=0.03, p_jump=0.05)
        expected = exact_rewards(z, done, 5, 10, 1.0, 2.0)
        state = inc.init_state(3, 10, z.shape[-1])
        rewards = []
        for t in range(z.shape[1]):
            backend = BACKENDS[(t // 7) % 2]  # switch every 7 steps
            state, r = inc.step(state, z[:, t], 5, 1.0, 2.0, backend=backend)
            state = inc.end_episodes(state, done[:, t])
            rewards.append(r)
        torch.testing.assert_close(
            torch.stack(rewards, 1), expected, rtol=1e-6, atol=1e-9
        )

    def test_inplace_updates_the_given_tensors(self):
        z, _ = random_rollout(2, 3, 2, 1, seed=14)
        state = inc.init_state(2, 4, z.shape[-1])
        kept = state.window.clone()
        for t in range(2):  # the first transition is the anchor: stored as 0
            new, _ = inc.step(state, z[:, t], 3, 1.0, 1.0, inplace=True)
            assert all(a is b for a, b in zip(new, state, strict=True))
        assert not torch.equal(state.window, kept) and state.length.tolist() == [2, 2]
        other, _ = inc.step(new, z[:, 2], 3, 1.0, 1.0)  # not in place
        assert other.window is not new.window and new.length.tolist() == [2, 2]

    def test_step_transitions_equals_the_exact_rewards(self):
        # the transform's path: parts in float32 / int64, ends and masks applied
        z, done = random_rollout(3, 160, 3, 2, seed=15, p_done=0.03, p_jump=0.05)
        gen = torch.Generator().manual_seed(16)
        mask = torch.rand(3, 160, generator=gen) < 0.8
        state = inc.init_state(3, 12, z.shape[-1])
        stepper = inc.KernelStepper(state)
        got = torch.zeros(3, 160, dtype=torch.float64)
        refreshed = []
        for t in range(160):
            s_t, a_t, s_next = z[:, t, :3].float(), z[:, t, 3:5], z[:, t, 5:]
            reward = stepper.step_transitions(
                s_t, a_t, s_next, 1.0, 0.7, ended=done[:, t], step_mask=mask[:, t]
            )
            got[:, t] = torch.from_numpy(reward)
            refreshed += stepper.refreshed.tolist()
        # rows were recomputed, one at a time (the one-query sweep) and more
        assert 1 in refreshed and max(refreshed) > 3
        # the reference: each env's own sequence of the steps it took
        for b in range(3):
            steps = mask[b].nonzero().squeeze(-1)
            zb = z[b : b + 1, steps].clone()
            zb[..., :3] = zb[..., :3].float().double()
            expected = exact_rewards(zb, done[b : b + 1, steps], 5, 12, 1.0, 0.7)
            torch.testing.assert_close(got[b, steps], expected[0], rtol=1e-6, atol=1e-9)
            assert (got[b, ~mask[b]] == 0).all()

    def test_step_transitions_leaves_the_state_on_non_finite_input(self):
        z, _ = random_rollout(2, 6, 2, 1, seed=17)
        state = inc.init_state(2, 4, z.shape[-1])
        stepper = inc.KernelStepper(state)
        for t in range(5):
            stepper.step_transitions(z[:, t, :2], z[:, t, 2:3], z[:, t, 3:], 1.0, 1.0)
        kept = [t.clone() for t in state]
        for bad in (float("nan"), float("inf")):
            a_t = z[:, 5, 2:3].clone()
            a_t[1, 0] = bad
            assert (
                stepper.step_transitions(z[:, 5, :2], a_t, z[:, 5, 3:], 1.0, 1.0)
                is None
            )
            assert all(torch.equal(a, b) for a, b in zip(kept, state, strict=True))

    def test_step_transitions_reads_trailing_dims_of_done_and_mask(self):
        # the transform hands done [N, 1] and "_step" [N, 1] as they come
        z, done = random_rollout(3, 40, 2, 1, seed=21, p_done=0.1)
        mask = torch.rand(3, 40, generator=torch.Generator().manual_seed(22)) < 0.7
        flat = inc.KernelStepper(inc.init_state(3, 6, z.shape[-1]))
        column = inc.KernelStepper(inc.init_state(3, 6, z.shape[-1]))
        for t in range(40):
            parts = (z[:, t, :2], z[:, t, 2:3], z[:, t, 3:])
            want = flat.step_transitions(
                *parts, 1.0, 1.0, ended=done[:, t], step_mask=mask[:, t]
            )
            got = column.step_transitions(
                *parts,
                1.0,
                1.0,
                ended=done[:, t, None],
                step_mask=mask[:, t, None],
            )
            assert np.array_equal(got, want)
            assert all(
                torch.equal(a, b) for a, b in zip(flat.state, column.state, strict=True)
            )
            ended_here = done[:, t] & mask[:, t]
            assert (flat.state.length[ended_here] == 0).all()
        assert done.any() and (~mask).any()

    @settings(max_examples=30, deadline=None)
    @given(
        dim=st.integers(1, 45),
        width=st.integers(1, 70),
        seed=st.integers(0, 2**16),
        data=st.data(),
    )
    def test_distance_sweeps_equal_the_plain_formula(self, dim, width, seed, data):
        from torchrl_maxconddiv._cpu_kernel import _sqdist

        x_dim = data.draw(st.integers(0, dim))
        lo = data.draw(st.integers(0, width - 1))
        hi = data.draw(st.integers(lo + 1, width))
        rng = np.random.default_rng(seed)
        window = rng.normal(size=(dim, width)) * rng.uniform(0.1, 30.0)
        queries = rng.normal(size=(3, dim)) * rng.uniform(0.1, 30.0)
        out3 = np.full((6, width), np.nan)
        out1 = np.full((6, width), np.nan)
        _sqdist(window, queries, 3, lo, hi, x_dim, out3)
        _sqdist(window, queries[1:2], 1, lo, hi, x_dim, out1)
        for r in range(3):
            diff = window[:, lo:hi] - queries[r][:, None]
            for part, rows in ((0, slice(0, x_dim)), (1, slice(x_dim, dim))):
                expected = (diff[rows] ** 2).sum(0)
                np.testing.assert_allclose(
                    out3[2 * r + part, lo:hi], expected, rtol=1e-13, atol=1e-300
                )
                if r == 1:
                    np.testing.assert_allclose(
                        out1[part, lo:hi], expected, rtol=1e-13, atol=1e-300
                    )
        assert np.isnan(out3[:, :lo]).all() and np.isnan(out3[:, hi:]).all()

    @pytest.mark.parametrize("threads", [1, 2])
    def test_step_trajectory_equals_stepping_and_the_exact_rewards(
        self, threads, monkeypatch
    ):
        from torchrl_maxconddiv import _cpu_kernel

        # MaxCondDivPostProc's path: T steps of every env in one call
        z, done = random_rollout(3, 90, 3, 2, seed=23, p_done=0.04, p_jump=0.05)
        width = 10
        one_call = inc.KernelStepper(inc.init_state(3, width, z.shape[-1]))
        stepped = inc.KernelStepper(inc.init_state(3, width, z.shape[-1]))
        previous = torch.get_num_threads()
        torch.set_num_threads(threads)
        monkeypatch.setattr(_cpu_kernel, "WORK_PER_THREAD", 1)  # threads as set
        try:
            got = np.concatenate(  # two batches: the state carries over
                [
                    one_call.step_trajectory(z[:, a:b], 5, 1.0, 0.8, done[:, a:b])
                    for a, b in ((0, 37), (37, 90))
                ],
                1,
            )
        finally:
            torch.set_num_threads(previous)
        want = np.stack(
            [
                stepped.step_transitions(
                    z[:, t, :3], z[:, t, 3:5], z[:, t, 5:], 1.0, 0.8, ended=done[:, t]
                )
                for t in range(90)
            ],
            1,
        )
        assert np.array_equal(got, want)
        assert all(
            torch.equal(a, b)
            for a, b in zip(one_call.state, stepped.state, strict=True)
        )
        expected = exact_rewards(z, done, 5, width, 1.0, 0.8)
        torch.testing.assert_close(
            torch.from_numpy(got), expected, rtol=1e-6, atol=1e-9
        )
        assert done.any()
        with pytest.raises(ValueError, match="done must be"):
            one_call.step_trajectory(z[:, :4], 5, 1.0, 0.8, done[:, :3])

    def test_step_transitions_checks_shapes(self):
        stepper = inc.KernelStepper(inc.init_state(2, 4, 5))
        s, a = torch.randn(2, 2), torch.randn(2, 1)
        with pytest.raises(ValueError, match="5 columns"):
            stepper.step_transitions(s, a, torch.randn(2, 3), 1.0, 1.0)
        with pytest.raises(ValueError, match=r"\[2, \.\]"):
            stepper.step_transitions(s[:1], a[:1], s[:1], 1.0, 1.0)

    @settings(max_examples=40, deadline=None)
    @given(
        values=st.lists(st.floats(-659.99, 0.0), min_size=1, max_size=70),
        seed=st.integers(0, 2**16),
    )
    def test_vexp_within_two_ulp(self, values, seed):
        import math

        import numpy as np

        from torchrl_maxconddiv._cpu_kernel import PLAIN_EXP_MIN, _vexp

        assert PLAIN_EXP_MIN == -660.0
        rng = np.random.default_rng(seed)
        x = np.concatenate([values, -rng.random(200) * 659.9])
        out = np.empty_like(x)
        _vexp(x, out, np.empty(len(x), dtype=np.int64), 0, len(x))
        reference = np.array([math.exp(v) for v in x.tolist()])
        assert np.all(np.abs(out - reference) <= 2 * np.spacing(reference))

    def test_vexp_is_zero_at_and_below_plain_exp_min(self):
        import numpy as np

        from torchrl_maxconddiv._cpu_kernel import EXP_MIN, PLAIN_EXP_MIN, _vexp

        x = np.array(
            [PLAIN_EXP_MIN, PLAIN_EXP_MIN - 1e-9, -680.0, EXP_MIN, -1e4, -np.inf]
        )
        out = np.full(len(x), 7.0)
        _vexp(x, out, np.empty(len(x), dtype=np.int64), 0, len(x))
        assert np.all(out == 0.0)

    def test_bad_backend(self):
        state = inc.init_state(1, 4, 3)
        with pytest.raises(ValueError, match="backend"):
            inc.step(state, torch.ones(1, 3), 2, 1.0, 1.0, backend="numba")
        with pytest.raises(ValueError, match="float64 state on the CPU"):
            inc.step(
                inc.init_state(1, 4, 3, dtype=torch.float32),
                torch.ones(1, 3),
                2,
                1.0,
                1.0,
                backend="cpu_kernel",
            )


@pytest.mark.parametrize("seed", [0, 1])
def test_refresh_simulation_counts_the_kernels_refreshes(seed):
    """``benchmarks.refresh_what_if`` models the kernel's refresh rule: its
    ``running`` bookkeeping refreshes the rows the kernel refreshes (up to
    kernel values a few ulps apart deciding a borderline bound), so its
    ``top_rest`` figure is a like-for-like estimate."""
    from benchmarks.refresh_what_if import simulate

    rng = np.random.default_rng(seed)
    width, x_dim, y_dim = 40, 3, 2
    z = np.cumsum(1.5 * rng.normal(size=(width + 300, x_dim + y_dim)), 0)
    state = inc.init_state(1, width, x_dim + y_dim)
    stepper = inc.KernelStepper(state)
    refreshed = 0
    for t, row in enumerate(torch.from_numpy(z)):
        stepper(row[None], x_dim, 1.0, 1.0)
        refreshed += int(stepper.refreshed[0]) if t >= width else 0
    sim = simulate(z - z[0], x_dim=x_dim, width=width)
    kernel_rate = refreshed / 300
    assert kernel_rate > 2  # the walk makes the refreshes this compares
    assert sim["running_rows_per_step"] == pytest.approx(kernel_rate, rel=0.01)
    assert sim["top_rest_rows_per_step"] < sim["running_rows_per_step"]


@pytest.mark.parametrize("scale", [0.05, 1.0])
def test_random_walk_benchmark_data(scale):
    """``benchmarks.run.walk_transitions``: ``(s, a, s')`` rows of one walk per
    env, ``s' = s + scale * u`` with ``a = u[:6]`` (two decimals); and the
    walk with steps of the order of sigma makes the kernel refresh rows at
    most steps, the case the benchmark is for."""
    from benchmarks.run import walk_transitions

    z = walk_transitions(3, 500, seed=1, scale=scale).double()
    assert z.shape == (500, 3, 17 + 6 + 17)
    s, a, s2 = z[..., :17], z[..., 17:23], z[..., 23:]
    torch.testing.assert_close(s[1:], s2[:-1], rtol=0, atol=0)  # one walk
    step = s2 - s  # both rounded to 0.01: within 0.01 of scale * u
    assert (a.abs() <= 1).all() and a.std() > 0.4
    assert ((step[..., :6] - scale * a).abs() <= 0.0101 + 0.005 * scale).all()
    assert (step.abs() <= scale + 0.0101).all()
    stepper = inc.KernelStepper(inc.init_state(3, 400, 40))
    refreshed = 0
    for t in range(500):
        stepper(z[t], 23, 1.0, 1.0)
        refreshed += int(stepper.refreshed.sum()) if t >= 400 else 0
    assert (refreshed / 300 > 10) == (scale == 1.0)


class TestTwoStacks:
    """``KernelStepper(two_stacks=True)`` (the transform's): the current
    half's cross sums of the former rows from suffix sums over a block of
    columns plus the columns pushed since, never by subtraction."""

    @staticmethod
    def stepped(z, done, x_dim, width, two_stacks, between=None):
        n_envs, steps, dim = z.shape
        stepper = inc.KernelStepper(inc.init_state(n_envs, width, dim), two_stacks)
        rewards, refreshed = [], 0
        for t in range(steps):
            if between is not None:
                between(t, stepper)
            rewards.append(stepper(z[:, t], x_dim, 1.0, 1.0))
            refreshed += int(stepper.refreshed.sum())
            inc.end_episodes(stepper.state, done[:, t], inplace=True)
        return torch.stack(rewards, 1), refreshed

    @pytest.mark.parametrize("seed", [0, 1])
    def test_exact_rewards_across_resets_and_jumps(self, seed):
        """Episode ends and 50-sigma jumps (sums on a log scale) in a walk
        whose steps are ~2 sigma: the stacks give the exact estimator's
        rewards, and those of the kernel without them."""
        z, done = random_rollout(
            3, 800, 8, 2, seed=seed, p_done=0.002, p_jump=0.01, scale=4.0
        )
        expected = exact_rewards(z, done, 10, 40, 1.0, 1.0)
        off, refreshed_off = self.stepped(z, done, 10, 40, False)
        on, refreshed_on = self.stepped(z, done, 10, 40, True)
        assert done.any() and (expected.abs() > 100).any()
        torch.testing.assert_close(off, expected, rtol=1e-6, atol=1e-9)
        torch.testing.assert_close(on, expected, rtol=1e-6, atol=1e-9)
        torch.testing.assert_close(on, off, rtol=1e-12, atol=1e-12)
        assert refreshed_on < 0.8 * refreshed_off  # the stacks were on

    def test_refreshes_drop_where_the_oldest_current_dominates(self):
        """The same walk in one episode without jumps: the oldest current
        transition dominates every former row's cross sums and leaves at each
        step. Subtracting it refreshes most former rows; the stacks, once on,
        almost none, with the exact rewards."""
        z, done = random_rollout(2, 600, 8, 2, seed=4, p_done=0.0, p_jump=0.0,
                                 scale=4.0)  # fmt: skip
        expected = exact_rewards(z, done, 10, 100, 1.0, 1.0)
        off, refreshed_off = self.stepped(z, done, 10, 100, False)
        on, refreshed_on = self.stepped(z, done, 10, 100, True)
        torch.testing.assert_close(on, expected, rtol=1e-6, atol=1e-9)
        torch.testing.assert_close(on, off, rtol=1e-12, atol=1e-12)
        assert refreshed_off / (2 * 600) > 15  # rows per env-step
        assert refreshed_on < 0.25 * refreshed_off

    def test_windows_changed_outside_the_kernel(self):
        """Some transitions pushed by the torch step on the same tensors,
        windows emptied, ``invalidate`` calls, between the kernel's steps:
        the stacks notice (or are told), are rebuilt, and every reward is
        the exact estimator's. (A window of 300: the torch steps fall in
        windows still filling, where no transition leaves.)"""
        z, done = random_rollout(
            1, 450, 8, 2, seed=3, p_done=0.0, p_jump=0.0, scale=4.0
        )
        done[:, 380] = True  # one episode end, after the window filled
        expected = exact_rewards(z, done, 10, 300, 1.0, 1.0)
        stepper = inc.KernelStepper(inc.init_state(1, 300, z.shape[-1]), True)
        got, refreshed = [], 0
        for t in range(z.shape[1]):
            if t % 37 == 36:  # this one by the torch step, into the same tensors
                new, reward = inc.step(
                    stepper.state, z[:, t], 10, 1.0, 1.0, backend="torch"
                )
                for held, value in zip(stepper.state, new, strict=True):
                    held.copy_(value)
            else:
                if t % 53 == 52:
                    stepper.invalidate()
                reward = stepper(z[:, t], 10, 1.0, 1.0)
                refreshed += int(stepper.refreshed.sum())
            got.append(reward)
            inc.end_episodes(stepper.state, done[:, t], inplace=True)
        assert done.any()
        torch.testing.assert_close(torch.stack(got, 1), expected, rtol=1e-6, atol=1e-9)
        _, refreshed_off = self.stepped(z, done, 10, 300, False)
        assert refreshed < 0.5 * refreshed_off  # the stacks were on

    def test_the_transforms_engine_takes_them(self):
        """``choose_engine`` (the transform's) steps float64 CPU windows with
        a stepper that has the stacks: the rewards of an env that turns them
        on equal those of a stepper without."""
        from torchrl_maxconddiv.engine import Engine, KernelEngine, choose_engine

        state = Engine.new_state(torch.Size([2]), 18, 100, "cpu")
        engine = choose_engine(state, 50, 1.0, 1.0)
        assert isinstance(engine, KernelEngine) and engine.stepper.two_stacks
        z, done = random_rollout(2, 300, 8, 2, seed=5, p_done=0.0, p_jump=0.0,
                                 scale=4.0)  # fmt: skip
        got = torch.stack(
            [engine.stepper(z[:, t], 10, 1.0, 1.0) for t in range(300)], 1
        )
        expected, _ = self.stepped(z, done, 10, 100, False)
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    log_m=st.lists(st.floats(-700.0, 6.0), min_size=3, max_size=3),
    scales=st.lists(st.floats(-2000.0, 0.0), min_size=3, max_size=3),
)
def test_reward_term_is_the_log_ratio(log_m, scales):
    """The divergence's log-domain term, log(B / (A1 A2)) of mantissas times
    exp(scales), against the plain formula in float64 logs (its one-log
    ratio and its three-log fallback, where the ratio leaves the floats)."""
    from torchrl_maxconddiv import _cpu_kernel as kernel

    ms = np.exp(np.array(log_m, dtype=np.float64)).reshape(3, 1)
    sc = np.array(scales, dtype=np.float64).reshape(3, 1)
    tiny = np.finfo(np.float64).tiny
    m = np.maximum(ms[:, 0], tiny)
    expected = (
        np.log(m[0]) - np.log(m[1]) - np.log(m[2]) + (sc[0, 0] - sc[1, 0] - sc[2, 0])
    )
    got = kernel._term(ms, sc, 0, 1, 2, 0)
    assert np.isfinite(got)
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("split", ["newest", "overlap"])
class TestNewestAndOverlapSplits:
    """The kernel's ``split="newest"`` (the current part is the newest
    transition alone) and ``"overlap"`` (the whole window; the former part of
    both is the oldest ``n - 1``) against the plain float64 formula of the
    reference, on fresh random windows with episode ends; and on far-apart
    data (sums on their log scale) against the package's log-domain
    estimator."""

    @staticmethod
    def _reference(state, x_dim, split):
        from reference import ccsd_reference

        win, lengths = inc.window_view(state)
        out = []
        for w, n in zip(win.numpy(), lengths.tolist(), strict=True):
            if n < 2:
                out.append(0.0)
                continue
            x, y = w[:n, :x_dim], w[:n, x_dim:]
            first = n - 1 if split == "newest" else 0
            out.append(ccsd_reference(x[:-1], y[:-1], x[first:], y[first:], 1.0))
        return np.array(out)

    @settings(max_examples=8, deadline=None)
    @given(seed=st.integers(0, 10_000), scale=st.sampled_from([0.2, 0.6, 1.5]))
    def test_matches_the_plain_formula(self, split, seed, scale):
        gen = torch.Generator().manual_seed(seed)
        n_envs, width, x_dim, dim = 3, 10, 3, 5
        state = inc.init_state(n_envs, width, dim)
        stepper = inc.KernelStepper(state, split=split)
        nonzero = 0
        for t in range(35):
            z = scale * torch.randn(n_envs, dim, generator=gen, dtype=torch.float64)
            reward = stepper(z, x_dim, 1.0, 1.0)
            np.testing.assert_allclose(
                reward.numpy(),
                self._reference(state, x_dim, split),
                rtol=1e-9,
                atol=1e-12,
            )
            nonzero += int((reward.abs() > 1e-3).sum())
            if t % 11 == 10:  # an episode ends
                state.length[t % n_envs] = 0
        assert nonzero > 20

    def test_far_apart_data_on_the_log_scale(self, split):
        from torchrl_maxconddiv.window import window_divergence

        gen = torch.Generator().manual_seed(7)
        state = inc.init_state(2, 12, 5)
        stepper = inc.KernelStepper(state, split=split)
        for _ in range(40):
            z = 30.0 * torch.randn(2, 5, generator=gen, dtype=torch.float64)
            reward = stepper(z, 3, 1.0, 1.0)
            win, lengths = inc.window_view(state)
            expected = window_divergence(
                win, lengths, 3, ccsd, split=split, sigma=1.0, sigma_y=1.0
            )
            torch.testing.assert_close(reward, expected, rtol=1e-9, atol=1e-9)
        assert (state.scale != 0).any()  # some sums did go to their log scale
        # isolated samples: the whole window barely differs from its oldest
        # n - 1 under "overlap" (~0.09 at n = 12), unlike the newest alone
        assert reward.abs().min() > (1.0 if split == "newest" else 0.05)

    def test_trajectory_and_unknown_splits_refused(self, split):
        state = inc.init_state(2, 8, 5)
        stepper = inc.KernelStepper(state, split=split)
        with pytest.raises(ValueError, match="halves only"):
            stepper.step_trajectory(
                torch.zeros(2, 3, 5), 3, 1.0, 1.0, torch.zeros(2, 3, dtype=torch.bool)
            )
        with pytest.raises(ValueError, match="split must be one of"):
            inc.KernelStepper(state, split="thirds")
