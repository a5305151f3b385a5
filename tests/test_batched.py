"""The batched trajectory path and MaxCondDivPostProc."""

from __future__ import annotations

import functools

import pytest
import torch
from envs_for_tests import DriftEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from test_incremental import exact_rewards, random_rollout
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_maxconddiv import MaxCondDivPostProc, MaxCondDivTransform, ccsd
from torchrl_maxconddiv.batched import masked_ccsd, trajectory_ccsd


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
            expected = ccsd(
                x[former], y[former], x[current], y[current], 0.8, sigma_y=1.3
            )
            torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)
        else:
            assert got == 0


class TestTrajectoryCCSD:
    @pytest.mark.parametrize("splits", [[150], [1, 149], [40, 60, 50], [7] * 21 + [3]])
    def test_batches_with_carry_equal_the_exact_per_step_rewards(self, splits):
        z, done = random_rollout(3, sum(splits), 3, 2, seed=len(splits), p_done=0.05)
        expected = exact_rewards(z, done, 5, 8, 1.0, 1.0)
        out, carry, start = [], None, 0
        for size in splits:
            r, carry = trajectory_ccsd(
                z[:, start : start + size],
                done[:, start : start + size],
                5,
                4,
                1.0,
                carry=carry,
                max_windows=17,
            )
            out.append(r)
            start += size
        torch.testing.assert_close(torch.cat(out, 1), expected, rtol=1e-6, atol=1e-9)

    def test_far_apart_windows_stay_finite(self):
        z, done = random_rollout(2, 120, 3, 2, seed=9, p_jump=0.1)
        got, _ = trajectory_ccsd(z.float(), done, 5, 5, 1.0)
        assert torch.isfinite(got).all() and got.abs().max() > 100


def make_env(seed, max_steps):
    return DriftEnv(max_steps=max_steps, seed=seed)


PATHS = ["batched", "incremental"]


class TestMaxCondDivPostProc:
    @pytest.mark.parametrize("path", PATHS)
    def test_collector_postproc_equals_env_side_transform(self, path):
        """Same data: rewards written at each step vs computed per batch."""
        fns = [functools.partial(make_env, i, k) for i, k in enumerate((5, 9, 14))]
        env = TransformedEnv(SerialEnv(3, fns), MaxCondDivTransform(3, 1.5))
        env.set_seed(0)
        postproc = MaxCondDivPostProc(3, 1.5, out_key="postproc_reward", path=path)
        collector = Collector(env, None, frames_per_batch=60, total_frames=180)
        for batch in collector:
            batch = postproc(batch.clone())
            torch.testing.assert_close(
                batch["next", "postproc_reward"],
                batch["next", "intrinsic_reward"],
                rtol=2e-3,
                atol=1e-6,
            )
        collector.shutdown()
        carried = postproc._carry_len if path == "batched" else postproc._window_len
        assert carried.shape == (3,) and carried.any()

    def test_in_a_collector(self):
        postproc = MaxCondDivPostProc(3, 1.5)
        collector = Collector(
            DriftEnv(max_steps=9),
            None,
            frames_per_batch=20,
            total_frames=40,
            postproc=postproc,
        )
        batches = list(collector)
        collector.shutdown()
        assert all(("next", "intrinsic_reward") in b.keys(True) for b in batches)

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
            assert a._carry_len.tolist() == [5, 5]  # 2 tau - 1 kept per env
        else:
            assert a._window_len.tolist() == [6, 6]  # the full windows
        # both paths give the env-side rewards: the same numbers
        other = MaxCondDivPostProc(3, 1.0, path=PATHS[path == "batched"])
        other(as_td(z[:, :20], done[:, :20]))
        r_other = other(as_td(z[:, 20:], done[:, 20:]))["next", "intrinsic_reward"]
        torch.testing.assert_close(ra, r_other, rtol=1e-5, atol=1e-6)
        with pytest.raises(RuntimeError, match="reset_carry"):
            a(as_td(z[:1, :5], done[:1, :5]))
        a.reset_carry()
        a(as_td(z[:1, :5], done[:1, :5]))

    def test_joint_is_refused(self):
        with pytest.raises(ValueError, match="conditional"):
            MaxCondDivPostProc(3, divergence="joint")

    def test_bad_path(self):
        with pytest.raises(ValueError, match="path"):
            MaxCondDivPostProc(3, path="fast")
