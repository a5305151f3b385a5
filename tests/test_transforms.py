"""MaxCondDivTransform: TorchRL's transform checklist and the window semantics."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import window_joint_rewards, window_rewards
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    LazyTensorStorage,
    ReplayBuffer,
    Unbounded,
)
from torchrl.envs import (
    Compose,
    EnvBase,
    GymEnv,
    ParallelEnv,
    RenameTransform,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform
from torchrl_maxconddiv.engine import Engine, KernelEngine

TAU, SIGMA = 3, 1.5
LENGTHS = (5, 8, 13)  # sub-env episode lengths: shorter than, near and above 2 tau
# The reward is stored in float32: against the float64 reference the largest
# relative error measured over this file's tests (kernel, torch-ops and compiled
# paths) is 5.9e-8, half a float32 ulp; 1e-6 leaves ~17x and fails a sigma of
# 1.5005 for 1.5. Steps with fewer than two transitions are exactly 0.
RTOL, ATOL = 1e-6, 1e-9
# forward() of the conditional divergence computes in the observations' dtype
# (float32 here), not in float64 as the step does: over 7,020 rewards of the
# envs below its largest error is 2.5e-6 absolute (1.4e-5 relative, on a reward
# of 0.015); 5e-5 absolute leaves ~20x, and still fails a sigma of 1.5005.
FORWARD_TOL = {"rtol": RTOL, "atol": 5e-5}


def make_env(max_steps=7, seed=0, transform=True, **kwargs):
    env = DriftEnv(max_steps=max_steps, seed=seed, **kwargs)
    if transform:
        env = TransformedEnv(env, MaxCondDivTransform(TAU, SIGMA))
    return env


def make_batched(cls, transform_inside: bool):
    fns = [
        functools.partial(make_env, max_steps=k, seed=i, transform=transform_inside)
        for i, k in enumerate(LENGTHS)
    ]
    if cls is ParallelEnv:
        env = ParallelEnv(len(fns), fns, mp_start_method="spawn")
    else:
        env = SerialEnv(len(fns), fns)
    if not transform_inside:
        env = TransformedEnv(env, MaxCondDivTransform(TAU, SIGMA))
    return env


def features(row, keys=("observation",)):
    """The observation keys of a ``[T]`` row, each flattened, concatenated in order."""
    t_len = row.shape[0]
    return np.concatenate(
        [row[key].reshape(t_len, -1).double().numpy() for key in keys], -1
    )


def assert_matches_reference(
    data,
    tau=TAU,
    sigma=SIGMA,
    sigma_y=None,
    key="intrinsic_reward",
    observation_keys=("observation",),
    done_key="done",
    reference=window_rewards,
    min_nontrivial=0.5,
    rtol=RTOL,
    atol=ATOL,
):
    """Compares the rewards of data [..., T] with the loop over its own triplets.

    Every row must hold a reward above 1e-3, and more than a fraction
    ``min_nontrivial`` of all steps, so that an all-zero reward cannot pass.
    """
    data = data.reshape(-1, data.shape[-1])
    nontrivial = []
    for row in data.unbind(0):
        expected = reference(
            features(row, observation_keys),
            row["action"].double().numpy(),
            features(row["next"], observation_keys),
            row["next"][done_key].numpy(),
            tau,
            sigma,
            sigma_y,
        )
        got = row["next"][key].squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, expected, rtol=rtol, atol=atol)
        assert (np.abs(expected) > 1e-3).any(), "a row without a non-trivial reward"
        nontrivial.append(np.abs(expected) > 1e-3)
    assert np.concatenate(nontrivial).mean() > min_nontrivial, "data too degenerate"


def triplet(root, nxt=None):
    """``(s_t, a_t, s_{t+1})`` of one step as float64 arrays (``nxt``: the root's
    own ``"next"`` when not given)."""
    nxt = root["next"] if nxt is None else nxt
    return tuple(
        v.double().numpy()
        for v in (root["observation"], root["action"], nxt["observation"])
    )


def last_reward(steps, tau=TAU, sigma=SIGMA):
    """The reference reward of the last of ``steps``, one episode's (s, a, s')."""
    s, a, s_next = (
        np.stack([np.asarray(step[i], np.float64) for step in steps]) for i in range(3)
    )
    return window_rewards(s, a, s_next, np.zeros(len(steps)), tau, sigma)[-1]


class TwoKeyDriftEnv(DriftEnv):
    """DriftEnv with a second float observation ``"velocity"`` of shape [2, 2],
    drawn afresh at every step (so that dropping either key changes the reward)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.observation_spec["velocity"] = Unbounded((2, 2))
        self._velocity_gen = torch.Generator().manual_seed(99)

    def _velocity(self):
        return torch.randn(2, 2, generator=self._velocity_gen)

    def _reset(self, tensordict):
        return super()._reset(tensordict).set("velocity", self._velocity())

    def _step(self, tensordict):
        return super()._step(tensordict).set("velocity", self._velocity())


class TwoGroupEnv(EnvBase):
    """Two envs, two groups ``"a"`` and ``"b"`` (e.g. agents), each with its own
    ``obs``, ``done`` and so its own reset key: two reset keys. Group a's
    episodes last ``A_LENGTHS`` steps (per env), b's ``B_LENGTHS``; a reset of
    one group leaves the other's state as it is. Reward: ``-|s'_a|``."""

    A_LENGTHS, B_LENGTHS = (3, 2), (5, 8)

    def __init__(self, seed: int = 0):
        super().__init__(batch_size=[2])
        group = {"shape": (2,)}
        self.observation_spec = Composite(
            {g: Composite(obs=Unbounded((2, 3)), **group) for g in "ab"}, **group
        )
        self.action_spec = Bounded(-1.0, 1.0, (2, 2))
        self.reward_spec = Unbounded((2, 1))
        flag = functools.partial(Categorical, 2, (2, 1), dtype=torch.bool)
        self.done_spec = Composite(
            {g: Composite(done=flag(), terminated=flag(), **group) for g in "ab"},
            **group,
        )
        self._lengths = {
            "a": torch.tensor(self.A_LENGTHS),
            "b": torch.tensor(self.B_LENGTHS),
        }
        self._weights = torch.randn(2, 3, generator=torch.Generator().manual_seed(5))
        self._gen = torch.Generator().manual_seed(seed)
        self._state = {g: torch.zeros(2, 3) for g in "ab"}
        self._count = {g: torch.zeros(2, dtype=torch.long) for g in "ab"}

    def _group(self, g):
        done = (self._count[g] >= self._lengths[g]).unsqueeze(-1)
        return TensorDict(
            obs=self._state[g].clone(),
            done=done,
            terminated=done.clone(),
            batch_size=[2],
        )

    def _reset(self, tensordict):
        for g in "ab":
            mask = torch.ones(2, dtype=torch.bool)
            if tensordict is not None and (g, "_reset") in tensordict.keys(True):
                mask = tensordict[g, "_reset"].reshape(2)
            fresh = torch.randn(2, 3, generator=self._gen)
            self._state[g] = torch.where(mask[:, None], fresh, self._state[g])
            self._count[g] = torch.where(mask, 0, self._count[g])
        return TensorDict({g: self._group(g) for g in "ab"}, batch_size=[2])

    def _step(self, tensordict):
        drift = tensordict["action"] @ self._weights
        for g in "ab":
            noise = 0.3 * torch.randn(2, 3, generator=self._gen)
            self._state[g] = self._state[g] + drift + noise
            self._count[g] += 1
        out = TensorDict({g: self._group(g) for g in "ab"}, batch_size=[2])
        return out.set("reward", -self._state["a"].norm(dim=-1, keepdim=True))

    def _set_seed(self, seed):
        self._gen.manual_seed(0 if seed is None else seed)


def window_sized_keys(data, tau=TAU):
    """Leaves that hold 2 tau or more numbers per step: none are allowed."""
    nb = data.batch_dims
    return [
        key
        for key, value in data.items(True, True)
        if value[(0,) * nb].numel() >= 2 * tau
    ]


class TestMaxCondDivTransform:
    # --------------------------------------------------------- semantics
    def test_single_env_matches_reference(self):
        env = make_env(max_steps=9)
        env.set_seed(0)
        data = env.rollout(40, break_when_any_done=False)
        assert data["next", "done"].sum() == 4  # several episodes, windows emptied
        assert_matches_reference(data)

    def test_reward_zero_until_two_transitions(self):
        # first step of each episode: one transition, exactly 0; second: one
        # former and one current transition, where the estimator reduces to
        # |s'_1 - s'_0|^2 / sigma_y^2 (x's kernel cancels; sigma_y != sigma)
        sigma_y = 0.7
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, sigma_y=sigma_y)
        )
        data = env.rollout(20, break_when_any_done=False)
        r = data["next", "intrinsic_reward"].squeeze(-1).double()
        assert r[0] == 0 and r[9] == 0 and r[18] == 0
        y = data["next", "observation"].double()
        for t in (1, 10, 19):
            closed_form = (y[t] - y[t - 1]).square().sum() / sigma_y**2
            assert closed_form > 1e-2
            torch.testing.assert_close(r[t], closed_form, rtol=RTOL, atol=0)
        assert_matches_reference(data, sigma_y=sigma_y)

    def test_gym_env_matches_reference(self):
        env = TransformedEnv(
            GymEnv("Pendulum-v1"), MaxCondDivTransform(tau=4, sigma=0.5)
        )
        env.set_seed(1)
        data = env.rollout(30)
        assert_matches_reference(data, tau=4, sigma=0.5)

    def test_discrete_one_hot_actions(self):
        env = TransformedEnv(
            GymEnv("MountainCar-v0"),
            MaxCondDivTransform(tau=4, sigma=1.0, sigma_y=0.005),
        )
        env.set_seed(2)
        data = env.rollout(25)
        assert data["action"].shape[-1] == 3  # one-hot, used as is
        assert_matches_reference(data, tau=4, sigma=1.0, sigma_y=0.005)

    @pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
    def test_serial_env_different_lengths(self, inside):
        env = make_batched(SerialEnv, inside)
        env.set_seed(0)
        data = env.rollout(30, break_when_any_done=False)
        assert_matches_reference(data)
        env.close()

    @pytest.mark.slow
    @pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
    def test_parallel_env_different_lengths(self, inside):
        env = make_batched(ParallelEnv, inside)
        env.set_seed(0)
        data = env.rollout(30, break_when_any_done=False)
        assert_matches_reference(data)
        env.close()

    def test_partial_reset_keeps_other_windows(self):
        env = make_batched(SerialEnv, transform_inside=False)
        transform = env.transform
        td = env.reset()
        for _ in range(4):
            td = env.rand_step(td)
            td = td["next"].exclude("intrinsic_reward", "reward")
        assert transform.window_state["length"].tolist() == [4, 4, 4]
        reset = torch.tensor([[False], [True], [False]])
        env.reset(td.set("_reset", reset))
        assert transform.window_state["length"].tolist() == [4, 0, 4]

    def test_batched_env_inside_equals_outside(self):
        outside = make_batched(SerialEnv, transform_inside=False)
        inside = make_batched(SerialEnv, transform_inside=True)
        outside.set_seed(3)
        inside.set_seed(3)
        torch.manual_seed(0)
        a = outside.rollout(20, break_when_any_done=False)
        torch.manual_seed(0)
        b = inside.rollout(20, break_when_any_done=False)
        torch.testing.assert_close(a["action"], b["action"])
        torch.testing.assert_close(
            a["next", "intrinsic_reward"], b["next", "intrinsic_reward"]
        )

    @settings(max_examples=12, deadline=None)
    @given(
        tau=st.integers(1, 5),
        lengths=st.lists(st.integers(2, 12), min_size=1, max_size=3),
        steps=st.integers(4, 30),
        sigma=st.floats(1.0, 3.0),
        sigma_y=st.floats(1.0, 3.0),
        seed=st.integers(0, 2**16),
    )
    def test_property_matches_reference(
        self, tau, lengths, steps, sigma, sigma_y, seed
    ):
        # episodes of >= 2 steps and rollouts of >= 4: every env has at least two
        # steps with a window of >= 2 transitions, and one of them a reward
        # > 1e-3 (each alone is below it for ~0.5 % of the draws at sigma_y = 3)
        fns = [
            functools.partial(DriftEnv, max_steps=k, seed=seed + i)
            for i, k in enumerate(lengths)
        ]
        transform = MaxCondDivTransform(tau, sigma, sigma_y=sigma_y)
        env = TransformedEnv(SerialEnv(len(fns), fns), transform)
        torch.manual_seed(seed)
        data = env.rollout(steps, break_when_any_done=False)
        assert_matches_reference(data, tau, sigma, sigma_y, min_nontrivial=0.0)

    def test_nested_keys_and_explicit_partial_reset(self):
        env = TransformedEnv(
            SerialEnv(2, [DriftEnv, DriftEnv]),
            Compose(
                RenameTransform(["observation"], [("agent", "obs")]),
                MaxCondDivTransform(
                    TAU,
                    SIGMA,
                    observation_keys=[("agent", "obs")],
                    out_key=("agent", "r_int"),
                ),
            ),
        )
        check_env_specs(env)
        env.set_seed(0)
        td, steps = env.reset(), []
        for _ in range(3):
            steps.append(env.rand_step(td))
            td = steps[-1]["next"].exclude(("agent", "r_int"), "reward")
        transform = env.transform[-1]
        td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        assert transform.window_state["length"].tolist() == [0, 3]
        # env 1 goes on with its window (7 transitions: the oldest one is
        # dropped), env 0 starts afresh
        torch.testing.assert_close(
            td[1]["agent", "obs"], steps[-1][1]["next", "agent", "obs"]
        )
        for _ in range(4):
            steps.append(env.rand_step(td))
            td = steps[-1]["next"].exclude(("agent", "r_int"), "reward")
        data = torch.stack(steps, -1)
        keys = {"key": ("agent", "r_int"), "observation_keys": [("agent", "obs")]}
        assert_matches_reference(data[1], **keys)
        assert_matches_reference(data[0, 3:], **keys)

    def test_transform_model(self):
        env = make_env(max_steps=9)
        data = env.rollout(20, break_when_any_done=False)
        expected = data["next", "intrinsic_reward"].clone()
        model = TensorDictSequential(MaxCondDivTransform(TAU, SIGMA))
        out = model(data.exclude(("next", "intrinsic_reward")))
        torch.testing.assert_close(out["next", "intrinsic_reward"], expected)

    # ------------------------------------------------------ data contents
    def test_rollout_holds_no_window(self):
        env = TransformedEnv(GymEnv("Pendulum-v1"), MaxCondDivTransform(tau=50))
        data = env.rollout(300)
        assert window_sized_keys(data, tau=50) == []
        assert ("next", "intrinsic_reward") in data.keys(True)

    def test_collector_matches_reference_and_holds_no_window(self):
        env = make_batched(SerialEnv, transform_inside=False)
        env.set_seed(0)
        collector = Collector(env, None, frames_per_batch=30, total_frames=90)
        batches = [batch.clone() for batch in collector]
        collector.shutdown()
        for batch in batches:
            assert window_sized_keys(batch) == []
        # the window carries over from one batch to the next
        data = torch.cat(batches, dim=-1)
        assert data.shape == (3, 30)
        assert_matches_reference(data)

    @pytest.mark.slow
    def test_multisync_collector(self):
        fns = [
            functools.partial(make_env, max_steps=k, seed=i)
            for i, k in enumerate((6, 9))
        ]
        collector = MultiSyncCollector(
            fns, None, frames_per_batch=40, total_frames=40, cat_results="stack"
        )
        batches = [batch.clone() for batch in collector]
        collector.shutdown()
        assert len(batches) == 1
        batch = batches[0]
        assert window_sized_keys(batch) == []
        assert_matches_reference(batch)

    @pytest.mark.slow
    def test_multiasync_collector(self):
        fns = [
            functools.partial(make_env, max_steps=k, seed=i)
            for i, k in enumerate((6, 9))
        ]
        collector = MultiAsyncCollector(fns, None, frames_per_batch=20, total_frames=20)
        batches = [batch.clone() for batch in collector]
        collector.shutdown()
        assert len(batches) == 1  # the first batch of a worker: starts at a reset
        assert window_sized_keys(batches[0]) == []
        assert_matches_reference(batches[0].unsqueeze(0))

    def test_device(self, device):
        env = make_env(max_steps=9, device=device)
        data = env.rollout(20, break_when_any_done=False)
        assert data["next", "intrinsic_reward"].device.type == device
        assert env.transform.window_state["window"].device.type == device
        assert_matches_reference(data.cpu())

    # -------------------------------------------------------- specs & co.
    def test_single_trans_env_check(self):
        check_env_specs(make_env())

    @pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
    def test_serial_env_check(self, inside):
        env = make_batched(SerialEnv, inside)
        check_env_specs(env)
        env.close()

    @pytest.mark.slow
    @pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
    def test_parallel_env_check(self, inside):
        env = make_batched(ParallelEnv, inside)
        check_env_specs(env)
        env.close()

    def test_reward_spec_declares_entry(self):
        env = make_env()
        spec = env.full_reward_spec
        assert spec["intrinsic_reward"].shape == spec["reward"].shape
        assert set(env.reward_keys) == {"reward", "intrinsic_reward"}
        with pytest.raises(KeyError):
            env.reward_key  # noqa: B018  (documented TorchRL behaviour)

    def test_transform_compose(self):
        # after a StepCounter that truncates episodes at 5 steps (the env's own
        # end at 9 is never reached): its done ends the windows
        env = TransformedEnv(
            DriftEnv(max_steps=9),
            Compose(StepCounter(max_steps=5), MaxCondDivTransform(TAU, SIGMA)),
        )
        check_env_specs(env)
        data = env.rollout(20, break_when_any_done=False)
        assert data["next", "truncated"].sum() == 4
        assert not data["next", "terminated"].any()
        assert_matches_reference(data)

    def test_clone_has_no_parent(self):
        env = make_env()
        clone = env.transform.clone()
        assert clone.parent is None
        assert clone.tau == TAU and clone.sigma == SIGMA

    def test_transform_no_env_forward(self):
        env = make_env(max_steps=9)
        data = env.rollout(30, break_when_any_done=False)
        expected = data["next", "intrinsic_reward"].clone()
        out = MaxCondDivTransform(TAU, SIGMA)(
            data.exclude(("next", "intrinsic_reward"))
        )
        torch.testing.assert_close(out["next", "intrinsic_reward"], expected)

    def test_transform_rb(self):
        env = make_env(max_steps=9)
        data = env.rollout(30, break_when_any_done=False)
        expected = data["next", "intrinsic_reward"].clone()
        rb = ReplayBuffer(storage=LazyTensorStorage(4), batch_size=1)
        rb.append_transform(MaxCondDivTransform(TAU, SIGMA))
        rb.extend(data.exclude(("next", "intrinsic_reward")).unsqueeze(0))
        sample = rb.sample()
        torch.testing.assert_close(sample["next", "intrinsic_reward"][0], expected)

    def test_forward_needs_time_dim(self):
        with pytest.raises(ValueError, match="time"):
            MaxCondDivTransform(TAU)(TensorDict())

    # -------------------------------------------------------- state dict
    def test_state_dict_round_trip(self):
        env = make_env(max_steps=50, seed=4)
        td, steps = env.reset(), []
        for _ in range(5):
            td = env.rand_step(td)
            steps.append(triplet(td))
            td = td["next"].exclude("intrinsic_reward", "reward")
        state = env.transform.state_dict()
        assert state["_window"].shape == (3 + 2 + 3, 2 * TAU)
        restored = MaxCondDivTransform(TAU, SIGMA)
        restored.load_state_dict(state)
        for name, value in restored.state_dict().items():
            torch.testing.assert_close(value, state[name], rtol=0, atol=0)
        # both continue identically from the same next transition: the saved
        # episode's 5 transitions and this one, as the reference has it
        root = td.set("action", torch.rand(2) * 2 - 1)
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        r_env = env.transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        r_restored = restored._step(root.clone(), nxt.clone())["intrinsic_reward"]
        expected = last_reward([*steps, triplet(root, nxt)])
        assert abs(expected) > 1e-3
        np.testing.assert_allclose(r_restored.item(), expected, rtol=RTOL)
        torch.testing.assert_close(r_env, r_restored)

    @pytest.mark.parametrize("how", ["deepcopy", "pickle", "clone"])
    def test_copies_step_their_own_buffers(self, how):
        import copy
        import pickle

        env = make_env(max_steps=50, seed=7)
        data = env.rollout(5)  # windows held, views and kernel cached
        transform = env.transform
        twin = {
            "deepcopy": lambda t: copy.deepcopy(t),
            "pickle": lambda t: pickle.loads(pickle.dumps(t)),
            "clone": lambda t: t.clone(),
        }[how](transform)
        assert twin.window_state["length"].tolist() == 5
        root = TensorDict(observation=torch.randn(3), action=torch.rand(2))
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        r_twin = twin._step(root.clone(), nxt.clone())["intrinsic_reward"]
        r_orig = transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        # the copy's window: the rollout's 5 transitions, then this one
        expected = last_reward([*map(triplet, data.unbind(0)), triplet(root, nxt)])
        assert abs(expected) > 1e-3
        np.testing.assert_allclose(r_twin.item(), expected, rtol=RTOL)
        torch.testing.assert_close(r_twin, r_orig)
        # the step landed in each one's own buffers (what state_dict saves)
        assert twin.window_state["length"].tolist() == 6
        assert transform.window_state["length"].tolist() == 6
        torch.testing.assert_close(
            twin.state_dict()["_window"], transform.window_state["window"]
        )

    def test_load_into_a_stepped_transform(self):
        # the transform caches views of its buffers (and the CPU kernel bound to
        # them): loading a state dict replaces the buffers, the cache follows
        env = make_env(max_steps=50, seed=5)
        td, steps = env.reset(), []
        for _ in range(6):
            td = env.rand_step(td)
            steps.append(triplet(td))
            td = td["next"].exclude("intrinsic_reward", "reward")
        saved = {k: v.clone() for k, v in env.transform.state_dict().items()}
        other = make_env(max_steps=50, seed=6)
        other.rollout(4)  # its own windows, views cached
        other.transform.load_state_dict(saved)
        root = td.set("action", torch.rand(2) * 2 - 1)
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        r_env = env.transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        r_other = other.transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        # the loaded window: the saved 6 transitions and this one (the oldest
        # dropped), not the 4 of its own rollout
        expected = last_reward([*steps, triplet(root, nxt)])
        assert abs(expected) > 1e-3
        np.testing.assert_allclose(r_other.item(), expected, rtol=RTOL)
        torch.testing.assert_close(r_env, r_other)
        torch.testing.assert_close(
            other.transform.window_state["window"], env.transform.window_state["window"]
        )

    # ------------------------------------------------------ reward modes
    def test_replace_reward(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, replace_reward=True)
        )
        check_env_specs(env)
        data = env.rollout(12, break_when_any_done=False)
        torch.testing.assert_close(
            data["next", "reward"], data["next", "intrinsic_reward"]
        )
        # the env's reward, -|s'|, is logged under extrinsic_reward
        torch.testing.assert_close(
            data["next", "extrinsic_reward"],
            -data["next", "observation"].norm(dim=-1, keepdim=True),
        )
        assert_matches_reference(data, key="reward")

    def test_beta_mix(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, beta=0.5)
        )
        check_env_specs(env)
        data = env.rollout(12, break_when_any_done=False)
        # r_E is the env's own -|s'|, r_I the reference, reward r_E + beta r_I
        extrinsic = -data["next", "observation"].norm(dim=-1, keepdim=True)
        torch.testing.assert_close(data["next", "extrinsic_reward"], extrinsic)
        assert_matches_reference(data)
        torch.testing.assert_close(
            data["next", "reward"],
            extrinsic + 0.5 * data["next", "intrinsic_reward"],
        )

    def test_exact_method_equals_incremental(self):
        rewards = {}
        for method in ("exact", "incremental"):
            env = TransformedEnv(
                DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, method=method)
            )
            env.set_seed(0)
            torch.manual_seed(0)
            rewards[method] = env.rollout(30, break_when_any_done=False)[
                "next", "intrinsic_reward"
            ]
        torch.testing.assert_close(rewards["exact"], rewards["incremental"])

    def test_kernel_path_equals_the_general_path(self, monkeypatch):
        # On CPU steps go straight from the tensordicts to the kernel; the
        # general path (cat, checks, torch bookkeeping) must give the same.
        rewards, calls = {}, []
        original = KernelEngine.step

        def general(*args):
            calls.append(1)
            return Engine.step(*args)  # cat, checks, then the kernel on z

        for path in ("kernel", "general"):
            if path == "general":
                monkeypatch.setattr(KernelEngine, "step", general)
            env = make_batched(SerialEnv, False)
            env.set_seed(0)
            torch.manual_seed(0)
            data = env.rollout(30, break_when_any_done=False)
            rewards[path] = data["next", "intrinsic_reward"]
            env.close()
        monkeypatch.setattr(KernelEngine, "step", original)
        assert len(calls) == 30 and data["next", "done"].any()
        assert torch.equal(rewards["kernel"], rewards["general"])
        assert_matches_reference(data)

    @pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float64])
    def test_kernel_path_other_dtypes(self, dtype, monkeypatch):
        # observations of any float dtype and bool one-hot actions: the direct
        # path casts what its gather cannot read, and equals the general path
        gen = torch.Generator().manual_seed(3)
        steps = [
            (
                torch.randn(2, 3, generator=gen).to(dtype),
                torch.eye(2, dtype=torch.bool)[torch.randint(2, (2,), generator=gen)],
                torch.randn(2, 3, generator=gen).to(dtype),
            )
            for _ in range(8)
        ]

        def run():
            transform = MaxCondDivTransform(tau=2, sigma=1.0)
            rewards = []
            for s, a, s2 in steps:
                root = TensorDict(observation=s, action=a, batch_size=[2])
                nxt = TensorDict(
                    observation=s2,
                    done=torch.zeros(2, 1, dtype=torch.bool),
                    reward=torch.zeros(2, 1),
                    batch_size=[2],
                )
                rewards.append(transform._step(root, nxt)["intrinsic_reward"])
            return torch.stack(rewards)

        direct = run()
        # the float64 reference on the same (cast) values, per env
        s, a, s2 = (
            torch.stack(v, 1).double().numpy() for v in zip(*steps, strict=True)
        )
        for b in range(2):
            expected = window_rewards(s[b], a[b], s2[b], np.zeros(8), 2, 1.0)
            assert (np.abs(expected[1:]) > 1e-2).all()
            got = direct[:, b, 0].double().numpy()
            np.testing.assert_allclose(got, expected, rtol=RTOL, atol=ATOL)
        monkeypatch.setattr(KernelEngine, "step", Engine.step)  # the general path
        assert torch.equal(direct, run())

    @pytest.mark.slow
    def test_compiled_step_matches_reference(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, compile=True)
        )
        assert_matches_reference(env.rollout(25, break_when_any_done=False))

    def test_joint_divergence(self):
        # MaxJDiv: the env-side transform (3 envs, episodes shorter than, near
        # and above 2 tau, sigma_y != sigma) and forward() on the same data,
        # [B, T] and [T], against the float64 joint reference, same windows
        kwargs = {"divergence": "joint", "sigma_y": 0.8}
        fns = [
            functools.partial(DriftEnv, max_steps=k, seed=i)
            for i, k in enumerate(LENGTHS)
        ]
        env = TransformedEnv(
            SerialEnv(len(fns), fns), MaxCondDivTransform(TAU, SIGMA, **kwargs)
        )
        env.set_seed(0)
        data = env.rollout(16, break_when_any_done=False)
        env.close()
        assert data["next", "done"].sum() == 3 + 2 + 1
        check = functools.partial(
            assert_matches_reference, sigma_y=0.8, reference=window_joint_rewards
        )
        check(data)
        # (the joint forward() steps the float64 window state: the step's tolerance)
        inputs = data.exclude(("next", "intrinsic_reward"))
        check(MaxCondDivTransform(TAU, SIGMA, **kwargs)(inputs.clone()))
        check(MaxCondDivTransform(TAU, SIGMA, **kwargs)(inputs[2].clone()))

    def test_several_observation_keys(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9),
            Compose(
                StepCounter(),
                MaxCondDivTransform(
                    TAU, SIGMA, observation_keys=["observation", "step_count"]
                ),
            ),
        )
        with pytest.raises(ValueError, match="observation 'step_count' has dtype"):
            env.rollout(3)  # step_count is an integer: must be cast first

    def test_several_observation_keys_match_reference(self):
        # two float keys, one [2, 2]: s = both flattened and concatenated in the
        # given order, at t and t+1, on the env side and in forward()
        keys = ["observation", "velocity"]
        env = TransformedEnv(
            TwoKeyDriftEnv(max_steps=9),
            MaxCondDivTransform(TAU, SIGMA, observation_keys=keys),
        )
        check_env_specs(env)
        data = env.rollout(20, break_when_any_done=False)
        assert_matches_reference(data, observation_keys=keys)
        out = MaxCondDivTransform(TAU, SIGMA, observation_keys=keys)(
            data.exclude(("next", "intrinsic_reward"))
        )
        assert_matches_reference(out, observation_keys=keys, **FORWARD_TOL)

    def test_nested_keys_explicit_done_and_reset_keys(self):
        # group b of a two-group env (the second reset key): nested
        # observation, done, reset and out keys. b's windows are emptied at b's
        # done (reset) only: a's resets, more frequent, leave them. On the env
        # side and in forward() (where only done_key marks the episode ends).
        keys = {
            "observation_keys": [("b", "obs")],
            "done_key": ("b", "done"),
            "out_key": ("b", "r_int"),
        }
        env = TransformedEnv(
            TwoGroupEnv(),
            MaxCondDivTransform(TAU, SIGMA, reset_key=("b", "_reset"), **keys),
        )
        check_env_specs(env)
        env.set_seed(0)
        data = env.rollout(14, break_when_any_done=False)
        a_done, b_done = data["next", "a", "done"], data["next", "b", "done"]
        assert b_done.sum() == 2 + 1 and (a_done & ~b_done).sum() >= 8
        check = functools.partial(
            assert_matches_reference,
            key=("b", "r_int"),
            observation_keys=[("b", "obs")],
            done_key=("b", "done"),
        )
        check(data)
        out = MaxCondDivTransform(TAU, SIGMA, **keys)(
            data.exclude(("next", "b", "r_int"))
        )
        check(out, **FORWARD_TOL)

    # ------------------------------------------------------------ errors
    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"tau": 0}, "^tau must"),
            ({"tau": 2.5}, "^tau must"),
            ({"sigma": 0.0}, "^sigma must be finite and > 0"),
            ({"sigma": -1.0}, "^sigma must be finite and > 0"),
            ({"sigma": math.nan}, "^sigma must be finite and > 0"),
            ({"sigma": math.inf}, "^sigma must be finite and > 0"),
            ({"sigma_y": 0.0}, "^sigma_y must be finite and > 0"),
            ({"sigma_y": -1.0}, "^sigma_y must be finite and > 0"),
            ({"sigma_y": math.nan}, "^sigma_y must be finite and > 0"),
            ({"sigma_y": math.inf}, "^sigma_y must be finite and > 0"),
            ({"beta": math.nan}, "^beta must be a finite real"),
            ({"beta": math.inf}, "^beta must be a finite real"),
            ({"divergence": "tv"}, "^divergence must"),  # kl, cmmd: valid now
            ({"beta": 1.0, "replace_reward": True}, "beta and replace_reward"),
            ({"method": "fast"}, "^method must"),
            ({"divergence": "joint", "method": "incremental"}, "method='exact'"),
            ({"observation_keys": []}, "^observation_keys must name at least one"),
            ({"observation_keys": ["obs", "obs"]}, "^observation_keys has duplicates"),
            (  # the same nested key, spelled twice
                {"observation_keys": [("a", "b"), ("a", ("b",))]},
                "^observation_keys has duplicates",
            ),
            (
                {"beta": 0.5, "out_key": "reward"},
                "^out_key and extrinsic_reward_key must differ from reward_key",
            ),
            (
                {"replace_reward": True, "out_key": "reward"},
                "^out_key and extrinsic_reward_key must differ from reward_key",
            ),
            (
                {"beta": 0.5, "extrinsic_reward_key": "reward"},
                "^out_key and extrinsic_reward_key must differ from reward_key",
            ),
        ],
    )
    def test_bad_config(self, kwargs, match):
        kwargs.setdefault("tau", 3)
        with pytest.raises(ValueError, match=match):
            MaxCondDivTransform(**kwargs)

    def test_unknown_done_key(self):
        # raised at the first step, before the window changes
        transform = MaxCondDivTransform(TAU, done_key="finished")
        with pytest.raises(KeyError, match="done key 'finished' not found"):
            TransformedEnv(DriftEnv(), transform).rollout(3)
        assert transform.window_state["length"].tolist() == 0

    def test_unknown_done_key_forward(self):
        data = make_env().rollout(3)
        with pytest.raises(KeyError, match="done key 'finished' not found"):
            MaxCondDivTransform(TAU, done_key="finished")(data)

    @pytest.mark.parametrize("mix", [{"beta": 0.5}, {"replace_reward": True}])
    def test_missing_reward_key_while_mixing(self, mix):
        env = TransformedEnv(
            DriftEnv(), MaxCondDivTransform(TAU, reward_key="env_reward", **mix)
        )
        with pytest.raises(KeyError, match="reward key 'env_reward' is not in"):
            env.reward_spec  # noqa: B018

    def test_missing_reward_key_while_mixing_forward(self):
        data = make_env().rollout(3).exclude(("next", "reward"))
        with pytest.raises(KeyError, match="reward key 'reward' not found"):
            MaxCondDivTransform(TAU, beta=0.5)(data)

    def test_several_reset_keys_need_reset_key(self):
        # two done groups, two reset keys: which one empties the windows is not
        # guessed (test_nested_keys_explicit_done_and_reset_keys passes it)
        transform = MaxCondDivTransform(
            TAU, observation_keys=[("b", "obs")], done_key=("b", "done")
        )
        env = TransformedEnv(TwoGroupEnv(), transform)
        assert env.reset_keys == [("a", "_reset"), ("b", "_reset")]
        with pytest.raises(RuntimeError, match="Got 2 reset keys .*pass reset_key"):
            env.rollout(6, break_when_any_done=False)  # a resets at step 2

    @pytest.mark.parametrize("method", ["incremental", "exact"])
    @pytest.mark.parametrize(
        "where, value, match",
        [
            ("s", math.inf, r"observation \['pos'\] at time t;"),
            ("s_next", math.inf, r"observation \['pos'\] at time t\+1;"),
            ("s_next", -math.inf, r"observation \['pos'\] at time t\+1;"),
            ("a", math.nan, r"action 'act';"),
            ("a", math.inf, r"action 'act';"),
        ],
        ids=["s-inf", "s_next-inf", "s_next-minus_inf", "a-nan", "a-inf"],
    )
    def test_non_finite_input_raises_and_keeps_window(
        self, where, value, match, method
    ):
        # a ValueError naming the key (and the time, for s), before any state
        # changes: the next finite steps give the reference's rewards. "exact"
        # takes the torch path, "incremental" the CPU kernel.
        transform = MaxCondDivTransform(
            2, 1.0, observation_keys="pos", action_key="act", method=method
        )
        gen = torch.Generator().manual_seed(11)
        steps = [
            {
                "s": torch.randn(2, 3, generator=gen),
                "a": torch.rand(2, 2, generator=gen),
                "s_next": torch.randn(2, 3, generator=gen),
            }
            for _ in range(6)
        ]

        def step(s, a, s_next):
            root = TensorDict(pos=s, act=a, batch_size=[2])
            nxt = TensorDict(
                pos=s_next,
                done=torch.zeros(2, 1, dtype=torch.bool),
                reward=torch.zeros(2, 1),
                batch_size=[2],
            )
            return transform._step(root, nxt)["intrinsic_reward"]

        rewards = [step(**kw) for kw in steps[:3]]
        held = {k: v.clone() for k, v in transform.state_dict().items()}
        bad = {k: v.clone() for k, v in steps[3].items()}
        bad[where][1, 2 if where != "a" else 1] = value
        with pytest.raises(ValueError, match=match):
            step(**bad)
        for name, buffer in transform.state_dict().items():
            torch.testing.assert_close(buffer, held[name], rtol=0, atol=0)
        rewards += [step(**kw) for kw in steps[3:]]
        got = torch.stack(rewards)[..., 0].double().numpy()
        for b in range(2):
            s, a, s_next = (
                np.stack([kw[k][b] for kw in steps]) for k in ("s", "a", "s_next")
            )
            expected = window_rewards(s, a, s_next, np.zeros(6), 2, 1.0)
            assert (np.abs(expected[1:]) > 1e-2).all()
            np.testing.assert_allclose(got[:, b], expected, rtol=RTOL, atol=ATOL)

    def test_unknown_observation_key(self):
        env = TransformedEnv(
            DriftEnv(), MaxCondDivTransform(TAU, observation_keys="obs")
        )
        with pytest.raises(KeyError, match="observation key 'obs' is not in"):
            env.observation_spec  # noqa: B018

    def test_unknown_action_key(self):
        env = TransformedEnv(DriftEnv(), MaxCondDivTransform(TAU, action_key="act"))
        with pytest.raises(KeyError, match="action key 'act' not found"):
            env.rollout(3)

    def test_integer_observation(self):
        env = TransformedEnv(DriftEnv(dtype=torch.int64), MaxCondDivTransform(TAU))
        with pytest.raises(ValueError, match="observation 'observation' has dtype"):
            env.observation_spec  # noqa: B018

    def test_nan_observation_raises_and_keeps_window(self):
        env = make_env(max_steps=20, nan_at=4)
        td = env.reset()
        for _ in range(3):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        window = env.transform.window_state["window"].clone()
        match = (
            r"non-finite value \(NaN or inf\) in the observation "
            r"\['observation'\] at time t\+1;"
        )
        with pytest.raises(ValueError, match=match):
            env.rand_step(td)
        assert env.transform.window_state["length"].item() == 3
        torch.testing.assert_close(env.transform.window_state["window"], window)

    def test_nan_after_a_finite_check_of_the_same_tensor(self):
        from torchrl_maxconddiv.intrinsic import all_finite

        values = torch.randn(5)
        assert all_finite(values)
        values[2] = float("nan")  # same tensor object, now not finite
        assert not all_finite(values)

    def test_steps_and_resets_keep_the_buffers(self):
        # the buffers are updated in place: the same tensors across steps and
        # episode resets (no copy of the state per step)
        env = make_env(max_steps=4, seed=8)
        env.rollout(2)
        window, length = (
            env.transform.window_state["window"],
            env.transform.window_state["length"],
        )
        data = env.rollout(11, break_when_any_done=False)  # resets at 4 and 8
        assert data["next", "done"].sum() >= 2
        assert env.transform.window_state["window"] is window
        assert env.transform.window_state["length"] is length
        assert length.item() == 11 % 4

    def test_batch_size_mismatch(self):
        used = make_env(max_steps=50)
        used.rollout(3)
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), used.transform.clone())
        td = env.reset()
        # pretend the clone still holds data
        env.transform.window_state["length"].fill_(1)
        with pytest.raises(RuntimeError, match="reset_window"):
            env.rand_step(td)
        env.transform.reset_window()
        env.rand_step(td)
        assert env.transform.window_state["length"].tolist() == [1, 1]
