"""Every use of a private TorchRL, tensordict or gymnasium name, in one place.

Each function here wraps one private name the package relies on, so that an
upstream rename breaks one function (and its test in ``tests/test_compat.py``)
instead of code spread over the package.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl._utils import seed_generator
from torchrl.envs.transforms import RNDTransform
from torchrl.envs.transforms.utils import _get_reset

__all__ = [
    "collector_carrier",
    "get_entry",
    "get_reset",
    "gym_env_of",
    "gym_env_state",
    "load_gym_env_state",
    "load_traj_pool",
    "next_seed",
    "rnd_init_statistics",
    "set_collector_carrier",
    "set_entry",
]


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


# ---------------------------------------------------------------- exact resume
def collector_carrier(collector: Any) -> TensorDictBase:
    """The tensordict a TorchRL ``Collector`` carries to its next step
    (``Collector._carrier``: observations, episode sums, step counts), which
    ``Collector.state_dict`` does not save."""
    return collector._carrier


def set_collector_carrier(collector: Any, carrier: TensorDictBase) -> None:
    """Puts back :func:`collector_carrier` (``Collector._carrier``)."""
    collector._carrier = carrier


def load_traj_pool(collector: Any, state: Mapping[str, Any]) -> None:
    """Sets the collector's next trajectory id (``Collector._traj_pool``) to the
    one in ``state`` (``Collector.state_dict()["traj_pool"]``, if present).

    ``Collector.load_state_dict`` restores it, then gives the carrier new ids
    (it cannot restore the carrier); a resume that puts the saved carrier back
    must put the counter back too, or every later trajectory id is off by the
    number of envs."""
    if "traj_pool" in state:
        collector._traj_pool.load_state_dict(state["traj_pool"])


def next_seed(seed: int) -> int:
    """The seed ``EnvBase.set_seed(seed)`` returns for the next env of a batch
    (``torchrl._utils.seed_generator``): ``SerialEnv`` seeds sub-env ``i + 1``
    with it."""
    return seed_generator(seed)


def gym_env_of(env: Any) -> gym.Env:
    """The gymnasium env inside a TorchRL ``GymEnv`` (``GymEnv._env``)."""
    return env._env


_PLAIN = (bool, int, float, str, bytes, type(None), np.ndarray, np.generic)


def _is_plain(value: Any) -> bool:
    if isinstance(value, (tuple, list)):
        return all(_is_plain(v) for v in value)
    return isinstance(value, _PLAIN)


def _layers(env: gym.Env) -> list[gym.Env]:
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def gym_env_state(env: gym.Env) -> dict[str, Any]:
    """Everything a gymnasium env needs to continue exactly where it is.

    For the env and each of its wrappers: every attribute that is a plain value
    (numbers, strings, arrays, tuples of them: MountainCar's ``state``, the
    maze's position, ``TimeLimit``'s step count) and the random generator
    ``_np_random``; for a MuJoCo env, a copy of its ``MjData`` (positions,
    velocities, warm start, derived quantities: all of it). Restore with
    :func:`load_gym_env_state` on an env built the same way.
    """
    layers = []
    for layer in _layers(env):
        attrs = {k: copy.deepcopy(v) for k, v in vars(layer).items() if _is_plain(v)}
        rng = vars(layer).get("_np_random")  # gymnasium's private generator
        if isinstance(rng, np.random.Generator):
            attrs["_np_random"] = copy.deepcopy(rng)
        layers.append({"type": type(layer).__qualname__, "attrs": attrs})
    data = getattr(env.unwrapped, "data", None)
    mujoco_data = None
    if type(data).__name__ == "MjData":
        mujoco_data = copy.copy(data)
    return {"layers": layers, "mujoco_data": mujoco_data}


def load_gym_env_state(env: gym.Env, state: Mapping[str, Any]) -> None:
    """Puts back a :func:`gym_env_state` into an env built the same way."""
    layers = _layers(env)
    saved = state["layers"]
    kinds = [type(layer).__qualname__ for layer in layers]
    if kinds != [layer["type"] for layer in saved]:
        raise RuntimeError(
            f"the env's wrappers {kinds} differ from the saved ones "
            f"{[layer['type'] for layer in saved]}."
        )
    for layer, entry in zip(layers, saved, strict=True):
        for key, value in entry["attrs"].items():
            setattr(layer, key, copy.deepcopy(value))
    if state["mujoco_data"] is not None:
        unwrapped = env.unwrapped
        mujoco.mj_copyData(unwrapped.data, unwrapped.model, state["mujoco_data"])
