"""The window split of MaxCondDivTransform (``split``) against plain float64 loops.

Each split is checked against a loop written here from its definition (window of
the last ``2 tau`` transitions of the episode; ``"halves"``: former = the oldest
``n // 2``, current = the rest; ``"overlap"``: former = the oldest ``n - 1``,
current = all ``n``; ``"newest"``: former = the oldest ``n - 1``, current = the
newest alone; 0 while ``n < 2``), with the plain-sum estimators of
``tests/reference.py``.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import ccsd_reference, joint_csd_reference
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_maxconddiv import MaxCondDivTransform, ccsd, joint_csd
from torchrl_maxconddiv.engine import ExactEngine, KernelEngine, Windows
from torchrl_maxconddiv.experiments import thought_experiment as te
from torchrl_maxconddiv.window import SPLITS, split_bounds, window_divergence

TAU, SIGMA = 3, 1.5
LENGTHS = (5, 8, 13)  # sub-env episode lengths: shorter than, near and above 2 tau
NEW_SPLITS = ("overlap", "newest")
# As in test_transforms.py: the reward is stored in float32, computed in float64.
RTOL, ATOL = 1e-6, 1e-9
REFERENCES = {"conditional": ccsd_reference, "joint": joint_csd_reference}


def cut(x, y, split):
    """Former and current parts of a window ``x`` ``[n, .]``, ``y``, oldest first."""
    if split == "halves":
        h = len(x) // 2
        return x[:h], y[:h], x[h:], y[h:]
    if split == "overlap":
        return x[:-1], y[:-1], x, y
    assert split == "newest"
    return x[:-1], y[:-1], x[-1:], y[-1:]


def reference_rewards(obs, action, next_obs, done, tau, split, divergence):
    """The reward of each step of ONE env's trajectory ``[T, .]``, by a plain loop."""
    window, rewards = [], []
    for t in range(len(obs)):
        window.append((np.concatenate([obs[t], action[t]]), next_obs[t]))
        window = window[-2 * tau :]
        if len(window) < 2:
            rewards.append(0.0)
        else:
            x = np.stack([w[0] for w in window])
            y = np.stack([w[1] for w in window])
            rewards.append(divergence(*cut(x, y, split)))
        if done[t]:
            window = []
    return np.asarray(rewards)


def assert_matches_reference(
    data, tau, split, sigma, sigma_y=None, divergence="conditional"
):
    """Every row of ``data`` ``[..., T]`` against :func:`reference_rewards`; at
    least one reward per row above 1e-3, so that all-zero rewards cannot pass."""
    estimator = functools.partial(REFERENCES[divergence], sigma=sigma, sigma_y=sigma_y)
    data = data.reshape(-1, data.shape[-1])
    for row in data.unbind(0):
        expected = reference_rewards(
            row["observation"].double().numpy(),
            row["action"].double().numpy(),
            row["next", "observation"].double().numpy(),
            row["next", "done"].squeeze(-1).numpy(),
            tau,
            split,
            estimator,
        )
        got = row["next", "intrinsic_reward"].squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, expected, rtol=RTOL, atol=ATOL)
        assert (np.abs(expected) > 1e-3).any(), "a row without a non-trivial reward"


def batched_env(transform, lengths=LENGTHS, seed=0):
    """A SerialEnv whose sub-envs end at different times (partial auto-resets)."""
    fns = [
        functools.partial(DriftEnv, max_steps=k, seed=seed + i)
        for i, k in enumerate(lengths)
    ]
    return TransformedEnv(SerialEnv(len(fns), fns), transform)


def rollout(transform, steps=30, lengths=LENGTHS, seed=0):
    env = batched_env(transform, lengths, seed)
    env.set_seed(seed)
    torch.manual_seed(seed)
    data = env.rollout(steps, break_when_any_done=False)
    env.close()
    return data


class TestSplitBounds:
    @pytest.mark.parametrize("n", range(2, 13))
    def test_definitions(self, n):
        assert split_bounds(n, "halves") == (n // 2, n // 2)
        assert split_bounds(n, "overlap") == (n - 1, 0)
        assert split_bounds(n, "newest") == (n - 1, n - 1)
        assert split_bounds(n) == split_bounds(n, "halves")

    @pytest.mark.parametrize("bad", ["thirds", "last", "Halves", None, 2])
    def test_unknown_split(self, bad):
        with pytest.raises(ValueError, match="^split must be one of halves, overlap"):
            split_bounds(6, bad)


class TestWindowDivergence:
    @settings(max_examples=25, deadline=None)
    @given(
        split=st.sampled_from(SPLITS),
        divergence=st.sampled_from(sorted(REFERENCES)),
        lengths=st.lists(st.integers(0, 8), min_size=1, max_size=4),
        x_dim=st.integers(1, 3),
        y_dim=st.integers(1, 3),
        sigma=st.floats(0.8, 3.0),
        seed=st.integers(0, 2**16),
    )
    def test_matches_reference_on_random_windows(
        self, split, divergence, lengths, x_dim, y_dim, sigma, seed
    ):
        g = torch.Generator().manual_seed(seed)
        window = torch.randn(len(lengths), 8, x_dim + y_dim, generator=g).double()
        fn = {"conditional": ccsd, "joint": joint_csd}[divergence]
        got = window_divergence(
            window, torch.tensor(lengths), x_dim, fn, split=split, sigma=sigma
        )
        for row, n in enumerate(lengths):
            if n < 2:
                assert got[row].item() == 0.0
                continue
            w = window[row, :n].numpy()
            parts = cut(w[:, :x_dim], w[:, x_dim:], split)
            expected = REFERENCES[divergence](*parts, sigma)
            np.testing.assert_allclose(got[row].item(), expected, rtol=1e-9, atol=1e-12)


class TestTransformSplits:
    @pytest.mark.parametrize("divergence", ["conditional", "joint"])
    @pytest.mark.parametrize("split", SPLITS)
    def test_batched_env_with_partial_resets_matches_reference(self, split, divergence):
        transform = MaxCondDivTransform(
            TAU, SIGMA, split=split, divergence=divergence, method="exact"
        )
        data = rollout(transform)
        assert data["next", "done"].any(-2).all()  # every sub-env was reset
        assert_matches_reference(data, TAU, split, SIGMA, divergence=divergence)

    @settings(max_examples=12, deadline=None)
    @given(
        split=st.sampled_from(NEW_SPLITS),
        tau=st.integers(1, 5),
        lengths=st.lists(st.integers(2, 12), min_size=1, max_size=3),
        steps=st.integers(4, 30),
        sigma=st.floats(1.0, 3.0),
        sigma_y=st.floats(1.0, 3.0),
        seed=st.integers(0, 2**16),
    )
    def test_property_matches_reference(
        self, split, tau, lengths, steps, sigma, sigma_y, seed
    ):
        transform = MaxCondDivTransform(tau, sigma, sigma_y=sigma_y, split=split)
        data = rollout(transform, steps, lengths, seed)
        assert_matches_reference(data, tau, split, sigma, sigma_y)

    @pytest.mark.parametrize("split", NEW_SPLITS)
    def test_explicit_partial_reset(self, split):
        env = batched_env(MaxCondDivTransform(TAU, SIGMA, split=split), (50, 50))
        env.set_seed(0)
        td, steps = env.reset(), []
        for _ in range(3):
            steps.append(env.rand_step(td))
            td = steps[-1]["next"].exclude("intrinsic_reward", "reward")
        td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        assert env.transform.window_state["length"].tolist() == [0, 3]
        for _ in range(5):  # env 1's window fills and drops its oldest
            steps.append(env.rand_step(td))
            td = steps[-1]["next"].exclude("intrinsic_reward", "reward")
        data = torch.stack(steps, -1)
        assert env.transform.window_state["length"].tolist() == [5, 2 * TAU]
        assert_matches_reference(data[1], TAU, split, SIGMA)
        assert_matches_reference(data[0, 3:], TAU, split, SIGMA)

    @pytest.mark.parametrize("split", SPLITS)
    @pytest.mark.parametrize("tau", [1, 3])
    def test_fewer_than_two_transitions_give_zero(self, split, tau):
        # one-step episodes: every window holds a single transition
        data = rollout(MaxCondDivTransform(tau, SIGMA, split=split), 8, (1, 1))
        reward = data["next", "intrinsic_reward"]
        assert torch.equal(reward, torch.zeros_like(reward))
        # longer episodes: the first step of each episode is exactly 0, and
        # the second is not
        data = rollout(MaxCondDivTransform(tau, SIGMA, split=split), 12, (4, 5))
        reward = data["next", "intrinsic_reward"].squeeze(-1)
        first = torch.ones_like(reward, dtype=torch.bool)
        first[:, 1:] = data["next", "done"].squeeze(-1)[:, :-1]
        assert torch.equal(reward[first], torch.zeros_like(reward[first]))
        second = torch.zeros_like(first)
        second[:, 1:] = first[:, :-1]
        assert (reward[second] != 0).all()

    @pytest.mark.parametrize("split", SPLITS)
    def test_forward_equals_the_env_steps(self, split):
        data = rollout(MaxCondDivTransform(TAU, SIGMA, split=split))
        out = MaxCondDivTransform(TAU, SIGMA, split=split)(
            data.exclude(("next", "intrinsic_reward"))
        )
        torch.testing.assert_close(
            out["next", "intrinsic_reward"],
            data["next", "intrinsic_reward"],
            rtol=RTOL,
            atol=5e-5 if split == "halves" else ATOL,  # halves: float32 batched
        )

    @pytest.mark.parametrize("split", NEW_SPLITS)
    def test_clone_and_state_dict_keep_the_split(self, split):
        env = batched_env(MaxCondDivTransform(TAU, SIGMA, split=split))
        env.set_seed(0)
        td = env.reset()
        for _ in range(4):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        original = env.transform
        clone = original.clone()
        loaded = MaxCondDivTransform(TAU, SIGMA, split=split)
        loaded.load_state_dict(original.state_dict())
        assert clone.split == split and "split='" + split + "'" in repr(clone)
        s, a, s_next = torch.randn(3, 3), torch.rand(3, 2), torch.randn(3, 3)
        done = torch.zeros(3, 1, dtype=torch.bool)
        rewards = [  # (the kernel's engine gives numpy, the exact one torch)
            torch.as_tensor(
                t._windows.prepare(torch.Size([3]), 8, "cpu").step(
                    s, a, s_next, done, None
                )
            )
            for t in (original, clone, loaded)
        ]
        assert rewards[0].abs().min() > 1e-3
        torch.testing.assert_close(rewards[1], rewards[0], rtol=0, atol=0)
        torch.testing.assert_close(rewards[2], rewards[0], rtol=0, atol=0)

    # ------------------------------------------------------ halves unchanged
    @pytest.mark.parametrize("method", ["incremental", "exact"])
    def test_halves_is_the_default_bit_for_bit(self, method):
        default = rollout(MaxCondDivTransform(TAU, SIGMA, method=method))
        halves = rollout(MaxCondDivTransform(TAU, SIGMA, method=method, split="halves"))
        assert torch.equal(
            default["next", "intrinsic_reward"], halves["next", "intrinsic_reward"]
        )
        assert_matches_reference(halves, TAU, "halves", SIGMA)

    def test_engines_by_split(self):
        engines = {}
        for split in SPLITS:
            transform = MaxCondDivTransform(TAU, SIGMA, split=split)
            rollout(transform, steps=3)
            engines[split] = (transform.method, type(transform._windows.engine))
        assert engines == {
            "halves": ("incremental", KernelEngine),
            "overlap": ("incremental", KernelEngine),  # the CPU kernel's O(tau d)
            "newest": ("incremental", KernelEngine),
        }
        exact = MaxCondDivTransform(TAU, SIGMA, split="newest", method="exact")
        rollout(exact, steps=3)
        assert type(exact._windows.engine) is ExactEngine

    # ---------------------------------------------------------------- errors
    @pytest.mark.parametrize("bad", ["thirds", "last", None])
    def test_unknown_split_raises(self, bad):
        match = r"^split must be one of halves, overlap, newest, got "
        with pytest.raises(ValueError, match=match):
            MaxCondDivTransform(TAU, split=bad)

    @pytest.mark.parametrize("split", NEW_SPLITS)
    def test_off_the_kernel_names_the_way_out(self, split):
        windows = Windows(TAU, SIGMA, SIGMA, split=split, compile=True)
        with pytest.raises(ValueError, match="CPU kernel only.*method='exact'"):
            windows.prepare(torch.Size([2]), 5, "cpu")

    @pytest.mark.parametrize("split", NEW_SPLITS)
    def test_incremental_equals_exact(self, split):
        # both engines on the same rollouts with partial resets, to rounding
        fast = rollout(MaxCondDivTransform(TAU, SIGMA, split=split), steps=40)
        exact = rollout(
            MaxCondDivTransform(TAU, SIGMA, split=split, method="exact"), steps=40
        )
        torch.testing.assert_close(
            fast["next", "intrinsic_reward"],
            exact["next", "intrinsic_reward"],
            rtol=1e-6,
            atol=1e-7,
        )
        assert fast["next", "intrinsic_reward"].abs().max() > 1e-3

    @pytest.mark.parametrize("split", NEW_SPLITS)
    def test_kl_needs_halves(self, split):
        with pytest.raises(ValueError, match="divergence='kl' needs split='halves'"):
            MaxCondDivTransform(TAU, split=split, divergence="kl")


class TestThoughtExperimentShares:
    """The thought experiment cuts its windows as the transform does."""

    def _path(self, t):
        g = torch.Generator().manual_seed(t)
        angles = torch.rand(t, generator=g, dtype=torch.float64) * 6.283
        moves = torch.stack([angles.cos(), angles.sin()], -1)
        states = torch.cat([torch.zeros(1, 2, dtype=torch.float64), moves.cumsum(0)])
        return states + 100.0, moves

    @pytest.mark.parametrize("split", SPLITS)
    @pytest.mark.parametrize("t", [1, 4, 9])
    def test_window_scores_are_the_transforms_reward(self, split, t):
        tau = 3
        states, moves = self._path(t)
        cands = torch.tensor([[[0.6, 0.8], [-1.0, 0.0]]], dtype=torch.float64)
        scores = te.window_scores(
            states[None], moves[None], cands, ccsd, window=2 * tau, split=split
        )[0]
        for c, cand in enumerate(cands[0]):
            obs = states[: t + 1]
            action = torch.cat([moves, cand[None]])
            data = TensorDict(
                {
                    "observation": obs,
                    "action": action,
                    "next": {
                        "observation": obs + action,
                        "done": torch.zeros(t + 1, 1, dtype=torch.bool),
                    },
                },
                batch_size=[t + 1],
            )
            transform = MaxCondDivTransform(tau, 1.0, split=split, method="exact")
            reward = transform(data)["next", "intrinsic_reward"][-1]  # float32
            torch.testing.assert_close(
                reward.double().squeeze(), scores[c], rtol=RTOL, atol=ATOL
            )

    def test_last_is_newest(self):
        kw = {"policies": ["maxconddiv"], "trials": 3, "steps": 30}
        last = te.run_thought_experiment(**kw, split="last")
        newest = te.run_thought_experiment(**kw, split="newest")
        np.testing.assert_array_equal(
            last["trajectories"]["maxconddiv"], newest["trajectories"]["maxconddiv"]
        )
