"""MaxCondDivTransform: TorchRL's transform checklist and the window semantics."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import window_rewards
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    GymEnv,
    ParallelEnv,
    RenameTransform,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform

TAU, SIGMA = 3, 1.5
LENGTHS = (5, 8, 13)  # sub-env episode lengths: shorter than, near and above 2 tau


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


def assert_matches_reference(
    data,
    tau=TAU,
    sigma=SIGMA,
    sigma_y=None,
    key="intrinsic_reward",
    degenerate_ok=False,
):
    """Compares the rewards of data [..., T] with the loop over its own triplets."""
    data = data.reshape(-1, data.shape[-1])
    for row in data.unbind(0):
        expected = window_rewards(
            row["observation"].numpy(),
            row["action"].numpy(),
            row["next", "observation"].numpy(),
            row["next", "done"].numpy(),
            tau,
            sigma,
            sigma_y,
        )
        got = row["next", key].squeeze(-1).double().numpy()
        np.testing.assert_allclose(got, expected, rtol=2e-3, atol=1e-6)
        if not degenerate_ok:
            assert (np.abs(expected) > 1e-3).mean() > 0.5, "test data too degenerate"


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
        env = make_env(max_steps=9)
        data = env.rollout(20, break_when_any_done=False)
        r = data["next", "intrinsic_reward"].squeeze(-1)
        # first step of each episode: window holds one transition
        assert r[0] == 0 and r[9] == 0 and r[18] == 0
        assert (r[1:9] != 0).all()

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
        assert transform._window_len.tolist() == [4, 4, 4]
        reset = torch.tensor([[False], [True], [False]])
        env.reset(td.set("_reset", reset))
        assert transform._window_len.tolist() == [4, 0, 4]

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
        lengths=st.lists(st.integers(1, 12), min_size=1, max_size=3),
        steps=st.integers(1, 30),
        seed=st.integers(0, 2**16),
    )
    def test_property_matches_reference(self, tau, lengths, steps, seed):
        fns = [
            functools.partial(DriftEnv, max_steps=k, seed=seed + i)
            for i, k in enumerate(lengths)
        ]
        env = TransformedEnv(SerialEnv(len(fns), fns), MaxCondDivTransform(tau, 2.0))
        torch.manual_seed(seed)
        data = env.rollout(steps, break_when_any_done=False)
        assert_matches_reference(data, tau, 2.0, degenerate_ok=True)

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
        td = env.reset()
        for _ in range(3):
            td = env.rand_step(td)
            assert ("next", "agent", "r_int") in td.keys(True)
            td = td["next"].exclude(("agent", "r_int"), "reward")
        transform = env.transform[-1]
        env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        assert transform._window_len.tolist() == [0, 3]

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
        assert env.transform._window.device.type == device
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
        env = TransformedEnv(
            DriftEnv(max_steps=9),
            Compose(StepCounter(), MaxCondDivTransform(TAU, SIGMA)),
        )
        check_env_specs(env)
        assert_matches_reference(env.rollout(20, break_when_any_done=False))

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
        td = env.reset()
        for _ in range(5):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        state = env.transform.state_dict()
        assert state["_window"].shape == (3 + 2 + 3, 2 * TAU)
        restored = MaxCondDivTransform(TAU, SIGMA)
        restored.load_state_dict(state)
        torch.testing.assert_close(restored._window, env.transform._window)
        # both continue identically from the same next transition
        root = td.set("action", torch.rand(2) * 2 - 1)
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        r_env = env.transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        r_restored = restored._step(root.clone(), nxt.clone())["intrinsic_reward"]
        assert r_env.abs() > 1e-3
        torch.testing.assert_close(r_env, r_restored)

    @pytest.mark.parametrize("how", ["deepcopy", "pickle", "clone"])
    def test_copies_step_their_own_buffers(self, how):
        import copy
        import pickle

        env = make_env(max_steps=50, seed=7)
        env.rollout(5)  # windows held, views and kernel cached
        transform = env.transform
        twin = {
            "deepcopy": lambda t: copy.deepcopy(t),
            "pickle": lambda t: pickle.loads(pickle.dumps(t)),
            "clone": lambda t: t.clone(),
        }[how](transform)
        assert twin._window_len.tolist() == 5
        root = TensorDict(observation=torch.randn(3), action=torch.rand(2))
        nxt = TensorDict(
            observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool)
        )
        r_twin = twin._step(root.clone(), nxt.clone())["intrinsic_reward"]
        r_orig = transform._step(root.clone(), nxt.clone())["intrinsic_reward"]
        torch.testing.assert_close(r_twin, r_orig)
        # the step landed in each one's own buffers (what state_dict saves)
        assert twin._window_len.tolist() == 6
        assert transform._window_len.tolist() == 6
        torch.testing.assert_close(twin.state_dict()["_window"], transform._window)

    def test_load_into_a_stepped_transform(self):
        # the transform caches views of its buffers (and the CPU kernel bound to
        # them): loading a state dict replaces the buffers, the cache follows
        env = make_env(max_steps=50, seed=5)
        td = env.reset()
        for _ in range(6):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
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
        assert r_env.abs() > 1e-3
        torch.testing.assert_close(r_env, r_other)
        torch.testing.assert_close(other.transform._window, env.transform._window)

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
        # the env's reward is logged under extrinsic_reward
        assert (data["next", "extrinsic_reward"] < 0).all()
        assert_matches_reference(data, key="reward")

    def test_beta_mix(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, beta=0.5)
        )
        check_env_specs(env)
        data = env.rollout(12, break_when_any_done=False)
        torch.testing.assert_close(
            data["next", "reward"],
            data["next", "extrinsic_reward"] + 0.5 * data["next", "intrinsic_reward"],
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
        original = MaxCondDivTransform._kernel_step
        for path in ("kernel", "general"):
            if path == "general":
                monkeypatch.setattr(
                    MaxCondDivTransform, "_kernel_step", lambda *a: calls.append(1)
                )
            env = make_batched(SerialEnv, False)
            env.set_seed(0)
            torch.manual_seed(0)
            data = env.rollout(30, break_when_any_done=False)
            rewards[path] = data["next", "intrinsic_reward"]
            env.close()
        monkeypatch.setattr(MaxCondDivTransform, "_kernel_step", original)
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
        monkeypatch.setattr(MaxCondDivTransform, "_kernel_step", lambda *a: None)
        assert torch.equal(direct, run()) and (direct[2:] != 0).all()

    @pytest.mark.slow
    def test_compiled_step_matches_reference(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, compile=True)
        )
        assert_matches_reference(env.rollout(25, break_when_any_done=False))

    def test_joint_divergence(self):
        env = TransformedEnv(
            DriftEnv(max_steps=9), MaxCondDivTransform(TAU, SIGMA, divergence="joint")
        )
        data = env.rollout(12, break_when_any_done=False)
        r = data["next", "intrinsic_reward"]
        assert torch.isfinite(r).all() and (r[1:9] > 0).all()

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
        with pytest.raises(ValueError, match="step_count"):
            env.rollout(3)  # step_count is an integer: must be cast first

    # ------------------------------------------------------------ errors
    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"tau": 0}, "tau"),
            ({"tau": 2.5}, "tau"),
            ({"tau": 3, "sigma": 0.0}, "sigma"),
            ({"tau": 3, "sigma": -1.0}, "sigma"),
            ({"tau": 3, "sigma": float("nan")}, "sigma"),
            ({"tau": 3, "sigma_y": 0.0}, "sigma_y"),
            ({"tau": 3, "divergence": "kl"}, "divergence"),
            ({"tau": 3, "beta": 1.0, "replace_reward": True}, "beta"),
            ({"tau": 3, "method": "fast"}, "method"),
            ({"tau": 3, "divergence": "joint", "method": "incremental"}, "exact"),
        ],
    )
    def test_bad_config(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            MaxCondDivTransform(**kwargs)

    def test_unknown_observation_key(self):
        env = TransformedEnv(
            DriftEnv(), MaxCondDivTransform(TAU, observation_keys="obs")
        )
        with pytest.raises(KeyError, match="obs"):
            env.observation_spec  # noqa: B018

    def test_unknown_action_key(self):
        env = TransformedEnv(DriftEnv(), MaxCondDivTransform(TAU, action_key="act"))
        with pytest.raises(KeyError, match="act"):
            env.rollout(3)

    def test_integer_observation(self):
        env = TransformedEnv(DriftEnv(dtype=torch.int64), MaxCondDivTransform(TAU))
        with pytest.raises(ValueError, match="observation"):
            env.observation_spec  # noqa: B018

    def test_nan_observation_raises_and_keeps_window(self):
        env = make_env(max_steps=20, nan_at=4)
        td = env.reset()
        for _ in range(3):
            td = env.rand_step(td)["next"].exclude("intrinsic_reward", "reward")
        window = env.transform._window.clone()
        with pytest.raises(ValueError, match="non-finite"):
            env.rand_step(td)
        assert env.transform._window_len.item() == 3
        torch.testing.assert_close(env.transform._window, window)

    def test_nan_after_a_finite_check_of_the_same_tensor(self):
        from torchrl_maxconddiv.transforms import _all_finite

        values = torch.randn(5)
        assert _all_finite(values)
        values[2] = float("nan")  # same tensor object, now not finite
        assert not _all_finite(values)

    def test_steps_and_resets_keep_the_buffers(self):
        # the buffers are updated in place: the same tensors across steps and
        # episode resets (no copy of the state per step)
        env = make_env(max_steps=4, seed=8)
        env.rollout(2)
        window, length = env.transform._window, env.transform._window_len
        data = env.rollout(11, break_when_any_done=False)  # resets at 4 and 8
        assert data["next", "done"].sum() >= 2
        assert env.transform._window is window
        assert env.transform._window_len is length
        assert length.item() == 11 % 4

    def test_batch_size_mismatch(self):
        used = make_env(max_steps=50)
        used.rollout(3)
        env = TransformedEnv(SerialEnv(2, [DriftEnv, DriftEnv]), used.transform.clone())
        td = env.reset()
        env.transform._window_len.fill_(1)  # pretend the clone still holds data
        with pytest.raises(RuntimeError, match="reset_window"):
            env.rand_step(td)
        env.transform.reset_window()
        env.rand_step(td)
        assert env.transform._window_len.tolist() == [1, 1]
