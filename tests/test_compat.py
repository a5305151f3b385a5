"""The private upstream names of torchrl_maxconddiv._compat still do what we use."""

from __future__ import annotations

import torch
from torchrl.envs.transforms import RNDTransform

from torchrl_maxconddiv import _compat


def test_rnd_init_statistics_creates_shared_statistics():
    net = torch.nn.Linear(4, 2)
    rnd = RNDTransform(net, torch.nn.Linear(4, 2))
    assert rnd.obs_rms is None and rnd.reward_rms is None
    _compat.rnd_init_statistics(rnd, 4)
    assert rnd.obs_rms.mean.shape == (4,)
    assert rnd.reward_rms is not None
    stats = rnd.obs_rms
    rnd._maybe_init_rms(torch.zeros(4))  # the first step keeps them
    assert rnd.obs_rms is stats


def test_get_entry_and_set_entry_use_the_string_methods():
    from tensordict import TensorDict

    td = TensorDict(a=torch.zeros(2), nested=TensorDict(b=torch.ones(2)))
    # the private string methods exist with the signatures we call
    assert td._get_str("a", None) is td.get("a")
    assert td._get_str("missing", None) is None
    assert _compat.get_entry(td, "a") is td.get("a")
    assert _compat.get_entry(td, ("nested", "b")) is td.get(("nested", "b"))
    assert _compat.get_entry(td, "missing") is None
    value = torch.full((2,), 3.0)
    _compat.set_entry(td, "c", value)
    assert td.get("c") is value
    _compat.set_entry(td, ("nested", "d"), value)
    assert td.get(("nested", "d")) is value


def test_get_reset_reads_the_mask_or_all_true():
    from tensordict import TensorDict

    mask = torch.tensor([[True], [False]])
    td = TensorDict({"_reset": mask}, batch_size=[2])
    assert _compat.get_reset("_reset", td).reshape(-1).tolist() == [True, False]
    everyone = _compat.get_reset("_reset", TensorDict(batch_size=[2]))
    assert everyone.dtype == torch.bool and everyone.tolist() == [True, True]
    nested = TensorDict({"agents": {"_reset": mask}}, batch_size=[2])
    got = _compat.get_reset(("agents", "_reset"), nested)
    assert got.reshape(-1).tolist() == [True, False]


class TestExactResumeNames:
    def test_collector_carrier_round_trip(self):
        from torchrl.collectors import Collector
        from torchrl.envs import GymEnv

        collector = Collector(
            GymEnv("Pendulum-v1"), None, frames_per_batch=4, total_frames=8
        )
        batch = next(iter(collector))
        carrier = _compat.collector_carrier(collector)
        torch.testing.assert_close(
            carrier["observation"], batch["next", "observation"][-1]
        )
        other = carrier.clone().apply(lambda t: t * 0 if t.is_floating_point() else t)
        _compat.set_collector_carrier(collector, other)
        assert _compat.collector_carrier(collector) is other
        collector.shutdown()

    def test_gym_env_state_continues_exactly(self):
        from torchrl.envs import GymEnv

        env = GymEnv("MountainCar-v0")
        inner = _compat.gym_env_of(env)
        assert type(inner.unwrapped).__name__ == "MountainCarEnv"
        inner.reset(seed=3)
        assert "_np_random" in vars(inner.unwrapped)  # gymnasium's generator
        saved = _compat.gym_env_state(inner)
        actions = [2, 2, 0, 1, 2]
        first = [inner.step(a)[0] for a in actions]
        draw = inner.unwrapped.np_random.random()
        _compat.load_gym_env_state(inner, saved)
        again = [inner.step(a)[0] for a in actions]
        assert inner.unwrapped.np_random.random() == draw  # the generator too
        assert any((a != first[0]).any() for a in first[1:])  # it moves
        for a, b in zip(first, again, strict=True):
            assert (a == b).all()


def test_next_seed_is_the_seed_set_seed_returns():
    """``next_seed`` is the seed ``EnvBase.set_seed`` hands the next sub-env."""
    from torchrl.envs import GymEnv

    env = GymEnv("MountainCar-v0")
    for seed in (0, 7, 12345):
        assert _compat.next_seed(seed) == env.set_seed(seed) != seed
    env.close()
