"""Every use of a private TorchRL, tensordict or gymnasium name, in one place.

Each function here wraps one private name the package relies on, so that an
upstream rename breaks one function (and its test in ``tests/test_compat.py``)
instead of code spread over the package.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.transforms import RNDTransform
from torchrl.envs.transforms.utils import _get_reset

__all__ = ["get_entry", "get_reset", "rnd_init_statistics", "set_entry"]


def get_entry(tensordict: TensorDictBase, key: NestedKey, default=None):
    """``tensordict.get(key, default)``, by the string lookup for a string key.

    The per-step path reads several entries and writes one; the public ``get``
    and ``set`` first work out the key's form. TorchRL's own step helpers
    (``torchrl.envs.utils``) call tensordict's private string methods
    ``_get_str`` / ``_set_str`` directly, as here.
    """
    if type(key) is str:
        return tensordict._get_str(key, default)
    return tensordict.get(key, default)


def set_entry(tensordict: TensorDictBase, key: NestedKey, value: Tensor) -> None:
    """``tensordict.set(key, value)``, by ``_set_str`` for a string key (see
    :func:`get_entry`)."""
    if type(key) is str:
        tensordict._set_str(key, value, inplace=False, validated=False)
    else:
        tensordict.set(key, value)


def get_reset(reset_key: NestedKey, tensordict: TensorDictBase) -> Tensor:
    """The reset mask under ``reset_key`` of ``tensordict`` (all True when
    absent), by TorchRL's private ``torchrl.envs.transforms.utils._get_reset``,
    as its own transforms read it."""
    return _get_reset(reset_key, tensordict)


def rnd_init_statistics(transform: RNDTransform, observation_dim: int) -> None:
    """Creates ``transform``'s running statistics now instead of at its first step.

    ``RNDLoss`` must share the transform's ``obs_rms`` object, which
    ``RNDTransform`` only creates at its first step
    (``RNDTransform._maybe_init_rms``).
    """
    transform._maybe_init_rms(torch.zeros(observation_dim))
