"""The sub-envs of a run in one gymnasium ``SyncVectorEnv``: one TorchRL step
for the whole batch.

A :class:`~torchrl.envs.SerialEnv` of ``K`` ``GymEnv`` steps each sub-env
through TorchRL's whole step (spec checks, tensordict reads and writes) and
then stacks the results: on MountainCar, with 4 sub-envs, that plumbing costs
more than the physics by two orders of magnitude.
:class:`ResumableVectorEnv` runs the same ``K`` gymnasium envs in a
``gymnasium.vector.SyncVectorEnv`` with auto-reset disabled (TorchRL's
partial resets, ``"_reset"``, become gymnasium's ``reset_mask``), wrapped once
by :class:`~torchrl.envs.GymWrapper`. Seeded like the ``SerialEnv`` (sub-env 0
gets ``seed``, sub-env ``i + 1`` the seed TorchRL's chain derives from sub-env
``i``'s), it gives the same observations, rewards and ends, step for step
(``tests/test_vector_env.py``), and resumes exactly.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
from torchrl.envs import GymWrapper

from torchrl_maxconddiv._compat import gym_env_state, load_gym_env_state, next_seed
from torchrl_maxconddiv.envs import gym_env_args

__all__ = ["ResumableVectorEnv"]


class ResumableVectorEnv(GymWrapper):
    """``num_envs`` gymnasium envs of ``make_env(name)`` stepped as one TorchRL env.

    The env of ``config.env_backend="vector"`` (the default): a ``GymWrapper``
    of a ``SyncVectorEnv`` whose auto-reset is disabled, batch size
    ``[num_envs]``, the specs of ``num_envs`` ``GymEnv(name)`` stacked.

    Args:
        name (str): an env name of :func:`~torchrl_maxconddiv.envs.make_env`.
        num_envs (int): the number of sub-envs.
        terminate_when_unhealthy (bool, optional): as in
            :func:`~torchrl_maxconddiv.envs.gym_env_args` (``None``: its
            default, ``False``).
        **kwargs: passed to ``GymWrapper``.

    Examples:
        >>> env = ResumableVectorEnv("mountaincar", 2)
        >>> _ = env.set_seed(0)
        >>> env.reset()["observation"].shape
        torch.Size([2, 2])
        >>> state = env.get_exact_state()
        >>> td = env.rand_step(env.reset())
        >>> env.set_exact_state(state)  # back to the reset
    """

    def __init__(
        self,
        name: str,
        num_envs: int,
        terminate_when_unhealthy: bool | None = None,
        **kwargs: Any,
    ) -> None:
        options = {}
        if terminate_when_unhealthy is not None:
            options["terminate_when_unhealthy"] = terminate_when_unhealthy
        env_id, gym_kwargs = gym_env_args(name, **options)
        make = functools.partial(gym.make, env_id, **gym_kwargs)
        vector = gym.vector.SyncVectorEnv(
            [make] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED
        )
        super().__init__(vector, **kwargs)

    @property
    def sub_envs(self) -> list[gym.Env]:
        """The gymnasium envs inside, in batch order."""
        return list(self._env.envs)

    def set_seed(
        self, seed: int | None = None, static_seed: bool = False
    ) -> int | None:
        """Seeds sub-env ``i`` as ``SerialEnv.set_seed`` does (one reset), and
        returns the seed of the env after the last, as it does."""
        seeds = []
        for _ in range(self.batch_size[0]):
            seeds.append(seed)
            if seed is not None and not static_seed:
                seed = next_seed(seed)
        self._set_seed(None if seeds[0] is None else seeds)
        return seed

    def _set_seed(self, seed: int | list[int] | None) -> None:
        self.reset(seed=seed)

    def get_exact_state(self) -> dict[str, Any]:
        """Every sub-env's gymnasium state and the vector env's own arrays."""
        return {
            "vector": gym_env_state(self._env),
            "sub_envs": [
                {"index": i, "gym": gym_env_state(env)}
                for i, env in enumerate(self.sub_envs)
            ],
        }

    def set_exact_state(
        self, state: Mapping[str, Any] | Sequence[Mapping[str, Any]]
    ) -> None:
        """Puts back :meth:`get_exact_state` (into an env built the same way)."""
        subs = state["sub_envs"]
        if len(subs) != len(self.sub_envs):
            raise RuntimeError(
                f"the state holds {len(subs)} sub-envs, this env has "
                f"{len(self.sub_envs)}."
            )
        load_gym_env_state(self._env, state["vector"])
        for i, (env, sub) in enumerate(zip(self.sub_envs, subs, strict=True)):
            if sub["index"] != i:
                raise RuntimeError(
                    f"sub-env {i} was given the state of sub-env {sub['index']}."
                )
            load_gym_env_state(env, sub["gym"])
