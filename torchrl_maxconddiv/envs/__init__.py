"""The paper's environments: gymnasium ids (registered on import) and ``make_env``.

Importing this package registers ``MaxCondDiv/Maze-v0``, ``MaxCondDiv/OpenGrid-v0``,
``MaxCondDiv/MazeLoops-v0``, ``MaxCondDiv/MountainCarLong-v0``,
``MaxCondDiv/Hopper-v0``, ``MaxCondDiv/HalfCheetah-v0`` and ``MaxCondDiv/Ant-v0``
with gymnasium (again and again without error), so
``GymEnv("MaxCondDiv/Maze-v0")`` works.
See ``docs/envs.md``.
"""

from torchrl_maxconddiv.envs.factory import (
    CONTINUOUS_ENVS,
    DISCRETE_ENVS,
    ENV_FACTS,
    ENV_NAMES,
    PAPER_CCSD,
    EnvFacts,
    env_facts,
    float_transforms,
    full_state,
    gym_env_args,
    make_env,
    paper_ccsd,
    position_transforms,
)
from torchrl_maxconddiv.envs.maze import (
    GOAL,
    LAYOUT_WALLS,
    MAZE_LOOPS_WALLS,
    MAZE_WALLS,
    START,
    MazeEnv,
)
from torchrl_maxconddiv.envs.registration import ENV_IDS, register_envs

register_envs()

__all__ = [
    "CONTINUOUS_ENVS",
    "DISCRETE_ENVS",
    "ENV_FACTS",
    "ENV_IDS",
    "ENV_NAMES",
    "EnvFacts",
    "GOAL",
    "LAYOUT_WALLS",
    "MAZE_LOOPS_WALLS",
    "MAZE_WALLS",
    "PAPER_CCSD",
    "START",
    "MazeEnv",
    "env_facts",
    "float_transforms",
    "full_state",
    "gym_env_args",
    "make_env",
    "paper_ccsd",
    "position_transforms",
    "register_envs",
]
