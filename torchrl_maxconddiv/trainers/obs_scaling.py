"""The paper PPO's observation scaling, for its networks and, optionally, for
the intrinsic reward.

One :class:`~torchrl.envs.transforms.rnd.RunningMeanStd` (TorchRL's, the one
``RNDTransform`` uses) holds the statistics; observations become
``clamp((obs - mean) / (std + 1e-8), -clip, clip)``, the reference code's
(``seolhokim/Mujoco-Pytorch``). :class:`ObservationScaler` is the module the
policy and the critic read through (its statistics are the policy's buffers:
checkpointed and evaluated with it); :class:`ScaleObservation` is the env
transform that writes the same values into the rollout, before the intrinsic
reward, when the reward is to see scaled observations
(``PPOConfig.reward_obs="scaled"``). Both read one statistics object, so they
never disagree. (The DQN's networks read a fixed map of the observation box
to ``[-1, 1]``, :data:`NORM_KEY`; ``DQNConfig.reward_obs="scaled"`` gives the
reward that one.)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import Transform
from torchrl.envs.transforms.rnd import RunningMeanStd

from torchrl_maxconddiv.trainers.config import ConfigError, check_choice

__all__ = [
    "NORM_KEY",
    "SCALED_KEY",
    "SCALED_REWARD_METHODS",
    "ObservationScaler",
    "ScaleObservation",
    "check_reward_obs",
    "reward_observation_key",
    "scale_observation",
]

#: Where the scaled observation is written.
SCALED_KEY = "observation_scaled"
#: Where the training env writes a bounded observation box mapped to
#: ``[-1, 1]`` (the DQN's networks read it).
NORM_KEY = "observation_norm"
#: The rewards that ``reward_obs="scaled"`` can give scaled observations.
SCALED_REWARD_METHODS = ("maxconddiv", "maxjdiv", "kl", "cmmd")


def reward_observation_key(config) -> str | None:
    """What the window divergence reads with ``reward_obs="scaled"``: the
    paper PPO's running scaling (:data:`SCALED_KEY`, its statistics shared
    with the policy), or the DQN's fixed map of the observation box
    (:data:`NORM_KEY`); ``None`` for the raw observation."""
    if getattr(config, "reward_obs", "raw") != "scaled":
        return None
    return NORM_KEY if config.algorithm == "dqn" else SCALED_KEY


def check_reward_obs(config) -> None:
    """``reward_obs`` is ``"raw"`` or ``"scaled"``, the latter for a window
    divergence only; a :class:`ConfigError` naming it otherwise."""
    check_choice("reward_obs", config.reward_obs, ("raw", "scaled"))
    if config.reward_obs == "scaled" and config.method not in SCALED_REWARD_METHODS:
        raise ConfigError(
            "reward_obs",
            f"'scaled' applies to {', '.join(SCALED_REWARD_METHODS)}, not "
            f"{config.method!r}.",
        )


def scale_observation(
    observation: torch.Tensor, stats: RunningMeanStd, clip: float
) -> torch.Tensor:
    """``clamp((observation - mean) / (std + 1e-8), -clip, clip)``."""
    std = stats.var.sqrt() + 1e-8
    return ((observation - stats.mean) / std).clamp(-clip, clip)


class ObservationScaler(nn.Module):
    """:func:`scale_observation` as a module, on its own statistics or on
    ``stats`` (shared with a :class:`ScaleObservation` of the env).

    The statistics change only through :meth:`update` (the paper PPO calls
    it after each update, with the batch's raw observations, as the
    reference code does): the collection and the update of one batch see the
    same ones. Before any update it is the identity, clipped.

    Examples:
        >>> scaler = ObservationScaler(2, clip=5.0)
        >>> scaler.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> scaler(torch.tensor([[1.0, 20.0], [1.0, 1e6]])).round(decimals=3)
        tensor([[0., 0.],
                [0., 5.]])
    """

    def __init__(
        self, dim: int, clip: float, stats: RunningMeanStd | None = None
    ) -> None:
        super().__init__()
        self.stats = RunningMeanStd(shape=(dim,)) if stats is None else stats
        self.clip = clip

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return scale_observation(observation, self.stats, self.clip)

    @torch.no_grad()
    def update(self, observations: torch.Tensor) -> None:
        """Adds ``observations`` ``[..., dim]`` to the running statistics."""
        self.stats.update(observations)


class ScaleObservation(Transform):
    """Writes :func:`scale_observation` of ``in_key`` as ``out_key`` (root and
    ``"next"``), with statistics it does not update itself.

    Args:
        stats (RunningMeanStd): the statistics, shared with the policy's
            :class:`ObservationScaler` (which updates them).
        clip (float): the clip of the scaled values.
        in_key, out_key: the raw and the scaled observation
            (``"observation"``, :data:`SCALED_KEY`).
    """

    def __init__(
        self,
        stats: RunningMeanStd,
        clip: float,
        in_key: str = "observation",
        out_key: str = SCALED_KEY,
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.stats = stats
        self.clip = clip

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        return scale_observation(observation, self.stats, self.clip)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=spec.shape, dtype=spec.dtype, device=spec.device
        )
        return observation_spec
