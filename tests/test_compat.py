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
