"""Gymnasium ids of the paper's environments, registered on import (idempotent)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = [
    "ANT_ID",
    "ENV_IDS",
    "HALFCHEETAH_ID",
    "HOPPER_ID",
    "MAZE_ID",
    "MAZE_LOOPS_ID",
    "MOUNTAINCAR_ID",
    "OPEN_GRID_ID",
    "register_envs",
]

MAZE_ID = "MaxCondDiv/Maze-v0"
MAZE_LOOPS_ID = "MaxCondDiv/MazeLoops-v0"
OPEN_GRID_ID = "MaxCondDiv/OpenGrid-v0"
MOUNTAINCAR_ID = "MaxCondDiv/MountainCarLong-v0"
HOPPER_ID = "MaxCondDiv/Hopper-v0"
HALFCHEETAH_ID = "MaxCondDiv/HalfCheetah-v0"
ANT_ID = "MaxCondDiv/Ant-v0"

_MUJOCO = "gymnasium.envs.mujoco"
# The x (Ant: x-y) position stays in the observation; no contact forces; the
# agent does not die when it falls (see docs/envs.md for why).
_REGISTRY: dict[str, dict[str, Any]] = {
    MAZE_ID: dict(
        entry_point="torchrl_maxconddiv.envs.maze:MazeEnv",
        max_episode_steps=1000,
        kwargs={"layout": "maze"},
    ),
    OPEN_GRID_ID: dict(
        entry_point="torchrl_maxconddiv.envs.maze:MazeEnv",
        max_episode_steps=1000,
        kwargs={"layout": "open"},
    ),
    MOUNTAINCAR_ID: dict(
        entry_point="gymnasium.envs.classic_control.mountain_car:MountainCarEnv",
        max_episode_steps=500,
    ),
    HOPPER_ID: dict(
        entry_point=f"{_MUJOCO}.hopper_v5:HopperEnv",
        max_episode_steps=1000,
        kwargs={
            "exclude_current_positions_from_observation": False,
            "terminate_when_unhealthy": False,
        },
    ),
    HALFCHEETAH_ID: dict(
        entry_point=f"{_MUJOCO}.half_cheetah_v5:HalfCheetahEnv",
        max_episode_steps=1000,
        kwargs={"exclude_current_positions_from_observation": False},
    ),
    ANT_ID: dict(
        entry_point=f"{_MUJOCO}.ant_v5:AntEnv",
        max_episode_steps=1000,
        kwargs={
            "exclude_current_positions_from_observation": False,
            "include_cfrc_ext_in_observation": False,
            "terminate_when_unhealthy": False,
        },
    ),
    MAZE_LOOPS_ID: dict(
        entry_point="torchrl_maxconddiv.envs.maze:MazeEnv",
        max_episode_steps=1000,
        kwargs={"layout": "loops"},
    ),
}

ENV_IDS: tuple[str, ...] = tuple(_REGISTRY)


def register_envs() -> None:
    """Registers every id of :data:`ENV_IDS` not yet in gymnasium's registry.

    Called when :mod:`torchrl_maxconddiv.envs` is imported; calling it again
    does nothing.
    """
    for env_id, spec in _REGISTRY.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, **spec)
