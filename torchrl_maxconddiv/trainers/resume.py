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

import numpy as np
import torch
from torchrl.envs import EnvBase

from torchrl_maxconddiv._compat import (
    collector_carrier,
    gym_env_state,
    load_gym_env_state,
    load_traj_pool,
    set_collector_carrier,
)

__all__ = [
    "gym_env_state",
    "load_gym_env_state",
    "load_rng_state",
    "restore_collector",
    "rng_state",
    "seed_everything",
    "snapshot_collector",
]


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
        "carrier": None if closed else collector_carrier(collector).clone(),
        "sub_envs": None if closed else env.get_exact_state(),
    }


def restore_collector(collector: Any, env: EnvBase, state: Mapping[str, Any]) -> None:
    """Puts back :func:`snapshot_collector` into a collector built the same way."""
    saved = state["collector"]
    # A random policy has no weights: nothing to load (strict would ask for them).
    collector.load_state_dict(saved, strict="policy_state_dict" in saved)
    if state["sub_envs"] is not None:
        env.set_exact_state(state["sub_envs"])
        set_collector_carrier(collector, state["carrier"].clone())
        load_traj_pool(collector, saved)  # the saved carrier's ids continue
