"""Every use of a private TorchRL, tensordict or gymnasium name, in one place.

Each function here wraps one private name the package relies on, so that an
upstream rename breaks one function (and its test in ``tests/test_compat.py``)
instead of code spread over the package.
"""

from __future__ import annotations

import torch
from torchrl.envs.transforms import RNDTransform

__all__ = ["rnd_init_statistics"]


def rnd_init_statistics(transform: RNDTransform, observation_dim: int) -> None:
    """Creates ``transform``'s running statistics now instead of at its first step.

    ``RNDLoss`` must share the transform's ``obs_rms`` object, which
    ``RNDTransform`` only creates at its first step
    (``RNDTransform._maybe_init_rms``).
    """
    transform._maybe_init_rms(torch.zeros(observation_dim))
