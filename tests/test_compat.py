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
