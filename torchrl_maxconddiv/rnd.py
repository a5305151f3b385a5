"""RND (Burda et al. 2019) from TorchRL's own ``RNDTransform`` and ``RNDLoss``.

"Exploration by Random Network Distillation": the reward is the error of a
trained *predictor* network at matching a fixed random *target* network on the
next observation. TorchRL implements both halves
(:class:`~torchrl.envs.transforms.RNDTransform`,
:class:`~torchrl.objectives.RNDLoss`); :func:`make_rnd` builds them around the
same two networks and one set of running statistics, and puts the transform on
the package's reward contract with
:class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardAdapter`.

Training mode matters: :class:`~torchrl.envs.TransformedEnv` puts a transform
in eval mode when it is attached, and ``RNDTransform`` only updates its
observation and reward statistics in training mode. Call ``env.train()`` after
building the env (the package's trainers do).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.transforms import RNDTransform
from torchrl.objectives import RNDLoss

from torchrl_maxconddiv._compat import rnd_init_statistics
from torchrl_maxconddiv.intrinsic import IntrinsicRewardAdapter

__all__ = ["make_rnd"]

_INNER_KEY = "_rnd_reward"


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def make_rnd(
    observation_dim: int,
    *,
    hidden: int = 256,
    feature_dim: int = 64,
    observation_key: NestedKey = "observation",
    normalize_obs: bool = True,
    normalize_reward: bool = True,
    update_fraction: float = 0.25,
    **contract,
) -> tuple[IntrinsicRewardAdapter, RNDLoss]:
    """An RND reward transform and the loss that trains its predictor.

    Args:
        observation_dim (int): size of the observation under
            ``observation_key``.

    Keyword Args:
        hidden (int): hidden width of both networks (two hidden layers).
            Defaults to 256.
        feature_dim (int): output size of both networks. Defaults to 64.
        observation_key (NestedKey): the observation. Defaults to
            ``"observation"``.
        normalize_obs, normalize_reward (bool): ``RNDTransform``'s running
            normalisations, shared with the loss. Default ``True``.
        update_fraction (float): ``RNDLoss``'s share of each batch. Defaults to
            0.25 (the paper's).
        **contract: ``out_key``, ``reward_key``, ``replace_reward``, ``beta``,
            ``extrinsic_reward_key``, ``done_key``, ``reset_key`` of
            :class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardAdapter`.

    Returns:
        ``(transform, loss)``: append ``transform`` to the env, call ``loss`` on
        collected batches (it reads ``("next", observation_key)``).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> transform, loss = make_rnd(3, hidden=16, feature_dim=8)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), transform)
        >>> _ = env.train()  # update the running statistics
        >>> data = env.rollout(4)
        >>> data["next", "intrinsic_reward"].shape
        torch.Size([4, 1])
        >>> loss(data)["loss_predictor"].backward()
    """
    sizes = [observation_dim, hidden, hidden, feature_dim]
    target, predictor = _mlp(sizes), _mlp(sizes)
    rnd = RNDTransform(
        target,
        predictor,
        in_keys=[observation_key],
        out_keys=[_INNER_KEY],
        normalize_obs=normalize_obs,
        normalize_reward=normalize_reward,
    )
    rnd_init_statistics(rnd, observation_dim)
    transform = IntrinsicRewardAdapter(rnd, _INNER_KEY, **contract)
    loss = RNDLoss(
        predictor, target, obs_rms=rnd.obs_rms, update_fraction=update_fraction
    )
    loss.set_keys(observation=("next", observation_key))
    return transform, loss
