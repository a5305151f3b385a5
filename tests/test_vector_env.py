"""The ``"vector"`` env backend: the same episodes as ``SerialEnv``, step for step."""

from __future__ import annotations

import functools
from itertools import islice

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from torchrl_maxconddiv.trainers import default_config
from torchrl_maxconddiv.trainers.train_env import (
    ResumableEnv,
    make_train_env,
    random_policy,
)
from torchrl_maxconddiv.trainers.vector_env import ResumableVectorEnv

KEYS = ["observation", "reward", "terminated", "truncated", "done"]


def _actions(env, steps: int, seed: int) -> list[torch.Tensor]:
    torch.manual_seed(seed)
    return [env.full_action_spec["action"].rand() for _ in range(steps)]


def _play(env, actions) -> tuple[list, int]:
    """Steps ``env`` through ``actions`` with TorchRL's partial resets; returns
    the transitions and how many steps reset some sub-envs but not all."""
    td = env.reset()
    out, partial = [], 0
    for action in actions:
        td["action"] = action
        td, next_td = env.step_and_maybe_reset(td)
        done = td["next", "done"].squeeze(-1)
        partial += bool(done.any() and not done.all())
        out.append((td["next"].select(*KEYS).clone(), next_td["observation"].clone()))
        td = next_td
    return out, partial


@pytest.mark.parametrize(
    "name, kwargs, steps",
    [
        ("hopper", {"terminate_when_unhealthy": True}, 120),
        ("maze", {}, 60),
        ("mountaincar", {}, 210),
    ],
)
def test_same_episodes_as_serial_env(name, kwargs, steps):
    """Seeded alike and given the same actions, the vector env and a
    ``SerialEnv`` of ``ResumableEnv`` give the same transitions, resets
    included (on Hopper some sub-envs end while others go on)."""
    n, seed = 3, 7
    serial = SerialEnv(n, functools.partial(ResumableEnv, name, **kwargs))
    vector = ResumableVectorEnv(name, n, **kwargs)
    assert serial.set_seed(seed) == vector.set_seed(seed)
    actions = _actions(vector, steps, seed)
    expected, partial_serial = _play(serial, actions)
    got, partial = _play(vector, actions)
    assert partial == partial_serial
    if name == "hopper":
        assert partial > 0, "no partial reset: the test does not test them"
    for (want, want_reset), (have, have_reset) in zip(expected, got, strict=True):
        for key in KEYS:
            torch.testing.assert_close(have[key], want[key], rtol=0, atol=0)
        torch.testing.assert_close(have_reset, want_reset, rtol=0, atol=0)
    serial.close()
    vector.close()


def test_exact_state_replays():
    """After ``set_exact_state`` the same actions give the same transitions."""
    env = ResumableVectorEnv("hopper", 2, terminate_when_unhealthy=True)
    env.set_seed(3)
    actions = _actions(env, 80, 3)
    td = env.reset()
    for action in actions[:20]:
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    state, carried = env.get_exact_state(), td.clone()
    runs = []
    for _ in range(2):
        td, rows = carried.clone(), []
        for action in actions[20:]:
            td["action"] = action
            td, next_td = env.step_and_maybe_reset(td)
            rows.append(td["next"].select(*KEYS).clone())
            td = next_td
        runs.append(rows)
        env.set_exact_state(state)
    for first, second in zip(*runs, strict=True):
        for key in KEYS:
            torch.testing.assert_close(first[key], second[key], rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="sub-envs"):
        env.set_exact_state({**state, "sub_envs": state["sub_envs"][:1]})


@pytest.mark.parametrize("method", ["maxconddiv", "re3"])
def test_train_env_rewards_match_serial(method):
    """The run's train env on either backend: same intrinsic rewards."""
    rewards = {}
    for backend in ("serial", "vector"):
        config = default_config(
            "mountaincar", method, num_envs=3, seed=5, env_backend=backend
        )
        env = make_train_env(config)
        torch.manual_seed(0)
        collector = Collector(
            env, random_policy(env), frames_per_batch=150, total_frames=450
        )
        rewards[backend] = torch.cat([b["next", "reward"] for b in collector])
        collector.shutdown()
    assert rewards["vector"].abs().sum() > 0
    torch.testing.assert_close(rewards["vector"], rewards["serial"], rtol=0, atol=0)


def test_resumed_collector_continues_the_trajectory_ids():
    """A collector restored from a snapshot gives the next batches the same
    trajectory ids as the uninterrupted one (episodes end in between)."""
    from torchrl_maxconddiv.trainers.resume import (
        restore_collector,
        snapshot_collector,
    )

    def collector_of(env):
        return Collector(env, random_policy(env), frames_per_batch=600,
                         total_frames=-1)  # fmt: skip

    config = default_config("mountaincar", "maxconddiv", num_envs=3, seed=2)
    env = make_train_env(config)
    torch.manual_seed(0)
    straight = collector_of(env)
    batches = [b["collector", "traj_ids"].clone() for b in islice(straight, 3)]
    straight.shutdown()
    env = make_train_env(config)
    torch.manual_seed(0)
    first = collector_of(env)
    next(iter(first))
    state, rng = snapshot_collector(first, env), torch.get_rng_state()
    first.shutdown()
    env = make_train_env(config)
    resumed = collector_of(env)
    restore_collector(resumed, env, state)
    torch.set_rng_state(rng)
    again = [b["collector", "traj_ids"].clone() for b in islice(resumed, 2)]
    resumed.shutdown()
    assert batches[2].max() > batches[0].max()  # new trajectories started
    for want, got in zip(batches[1:], again, strict=True):
        assert torch.equal(got, want)
