"""Exact resume: the state of gymnasium envs, of the global RNGs, of the collector.

What a checkpoint holds beyond ``state_dict()`` of the modules: every plain
attribute and the random generator of each gymnasium wrapper (and MuJoCo's
``MjData``), the torch / numpy / ``random`` generators, and the collector's
carried tensordict of the next step, so that a resumed run continues bit for
bit as the uninterrupted one (``docs/training.md``, "Checkpoints").
"""

from __future__ import annotations

import copy
import random
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from torchrl.envs import EnvBase

__all__ = [
    "gym_env_state",
    "load_gym_env_state",
    "load_rng_state",
    "restore_collector",
    "rng_state",
    "seed_everything",
    "snapshot_collector",
]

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
        rng = vars(layer).get("_np_random")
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


def seed_everything(seed: int) -> None:
    """Seeds torch, numpy's and Python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def rng_state() -> dict[str, Any]:
    """The global generators' states (torch, numpy, ``random``)."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def load_rng_state(state: Mapping[str, Any]) -> None:
    """Puts back :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def snapshot_collector(collector: Any, env: EnvBase) -> dict[str, Any]:
    """The collector's and the env's state at a batch boundary.

    ``collector.state_dict()`` (frames, iterations, the outer transforms: the
    MaxCondDiv windows), the carried tensordict of the next step (observations,
    episode sums and step counts: TorchRL does not save it), and each sub-env's
    :meth:`ResumableEnv.get_exact_state`. At the end of training the collector
    has closed the env: only the collector's counters are kept then.
    """
    closed = env.is_closed
    return {
        "collector": copy.deepcopy(collector.state_dict()),
        "carrier": None if closed else collector._carrier.clone(),
        "sub_envs": None if closed else env.get_exact_state(),
    }


def restore_collector(collector: Any, env: EnvBase, state: Mapping[str, Any]) -> None:
    """Puts back :func:`snapshot_collector` into a collector built the same way."""
    saved = state["collector"]
    # A random policy has no weights: nothing to load (strict would ask for them).
    collector.load_state_dict(saved, strict="policy_state_dict" in saved)
    if state["sub_envs"] is not None:
        env.set_exact_state(state["sub_envs"])
        collector._carrier = state["carrier"].clone()
