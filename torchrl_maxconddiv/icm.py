r"""ICM: the Intrinsic Curiosity Module of Pathak et al. (2017), in TorchRL pieces.

"Curiosity-driven Exploration by Self-supervised Prediction". Three networks
share one :class:`ICMModule`:

- an encoder :math:`\phi(s)`;
- an inverse model :math:`g(\phi(s_t), \phi(s_{t+1})) \to \hat a_t`, whose loss
  shapes the features so that they hold what the agent's actions affect;
- a forward model :math:`f(\phi(s_t), a_t) \to \hat\phi(s_{t+1})`.

:class:`ICMTransform` writes the reward
:math:`r_t = \frac{\eta}{2} \| f(\phi(s_t), a_t) - \phi(s_{t+1}) \|_2^2` on the
package's reward contract, under ``torch.no_grad``; :class:`ICMLoss` (a
:class:`~torchrl.objectives.LossModule`) trains the three networks on collected
transitions with :math:`(1 - \beta) L_I + \beta L_F` (the paper's eq. 7, with
:math:`\beta = 0.2`): :math:`L_F` the forward error above (the encoder gets
the gradients of both losses, as in the paper's code), :math:`L_I` the
cross-entropy of the action for discrete
(one-hot) actions and its mean squared error for continuous ones. Give both the
same :class:`ICMModule`; the training loop calls the loss on every batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from torchrl_maxconddiv.intrinsic import IntrinsicRewardTransform

__all__ = ["ICMLoss", "ICMModule", "ICMTransform"]


def _mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, out_features)
    )


def _check_positive(name: str, value, *, integer: bool = False) -> None:
    if integer:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")
    elif (
        isinstance(value, bool)
        or not isinstance(value, Real)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}.")


class ICMModule(nn.Module):
    """The encoder, inverse and forward models of ICM.

    Args:
        observation_dim (int): size of the (flattened) observation.
        action_dim (int): size of the action (the number of actions for
            one-hot discrete actions).

    Keyword Args:
        discrete (bool): one-hot discrete actions (the inverse model then
            outputs logits). Defaults to ``False``.
        feature_dim (int): size of :math:`\\phi(s)`. Defaults to 64.
        hidden (int): hidden width of the three MLPs. Defaults to 256.

    Examples:
        >>> icm = ICMModule(3, 2)
        >>> s, a, s2 = torch.randn(5, 3), torch.rand(5, 2), torch.randn(5, 3)
        >>> icm.forward_error(s, a, s2).shape
        torch.Size([5])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        discrete: bool = False,
        feature_dim: int = 64,
        hidden: int = 256,
    ) -> None:
        super().__init__()
        for name, value in (
            ("observation_dim", observation_dim),
            ("action_dim", action_dim),
            ("feature_dim", feature_dim),
            ("hidden", hidden),
        ):
            _check_positive(name, value, integer=True)
        self.discrete = bool(discrete)
        self.action_dim = action_dim
        self.encoder = _mlp(observation_dim, hidden, feature_dim)
        self.inverse_model = _mlp(2 * feature_dim, hidden, action_dim)
        self.forward_model = _mlp(feature_dim + action_dim, hidden, feature_dim)

    def predict_next_features(self, features: Tensor, action: Tensor) -> Tensor:
        return self.forward_model(torch.cat([features, action], -1))

    def forward_error(
        self, state: Tensor, action: Tensor, next_state: Tensor
    ) -> Tensor:
        """``||f(phi(s), a) - phi(s')||^2`` per sample (summed over features)."""
        phi, phi_next = self.encoder(state), self.encoder(next_state)
        predicted = self.predict_next_features(phi, action.to(phi.dtype))
        return (predicted - phi_next).square().sum(-1)


class ICMTransform(IntrinsicRewardTransform):
    r"""ICM's intrinsic reward at each step, the forward model's feature error.

    :math:`r_t = \frac{\eta}{2} \|f(\phi(s_t), a_t) - \phi(s_{t+1})\|^2`,
    Pathak et al. (2017). The networks are those of ``icm``, trained elsewhere
    by :class:`ICMLoss`; the transform only evaluates them (no gradient) and
    keeps no per-env state.

    Args:
        icm (ICMModule): the networks, shared with :class:`ICMLoss`.

    Keyword Args:
        eta (float): the reward scale :math:`\eta`, ``> 0``. Defaults to 1.
        observation_keys, action_key, out_key, reward_key, replace_reward,
            beta, extrinsic_reward_key, done_key, reset_key: the reward
            contract, see
            :class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> icm = ICMModule(3, 1)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ICMTransform(icm))
        >>> r = env.rollout(4)["next", "intrinsic_reward"]
        >>> r.shape, bool((r > 0).all())
        (torch.Size([4, 1]), True)
    """

    _name = "ICMTransform"

    def __init__(
        self,
        icm: ICMModule,
        *,
        eta: float = 1.0,
        observation_keys: NestedKey | Sequence[NestedKey] = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey = "intrinsic_reward",
        reward_key: NestedKey = "reward",
        replace_reward: bool = False,
        beta: float | None = None,
        extrinsic_reward_key: NestedKey = "extrinsic_reward",
        done_key: NestedKey = "done",
        reset_key: NestedKey | None = None,
    ) -> None:
        super().__init__(
            observation_keys=observation_keys,
            action_key=action_key,
            out_key=out_key,
            reward_key=reward_key,
            replace_reward=replace_reward,
            beta=beta,
            extrinsic_reward_key=extrinsic_reward_key,
            done_key=done_key,
            reset_key=reset_key,
        )
        if not isinstance(icm, ICMModule):
            raise TypeError(f"icm must be an ICMModule, got {type(icm).__name__}.")
        _check_positive("eta", eta)
        self.icm = icm
        self.eta = float(eta)

    def _rewards(self, s_t: Tensor, a_t: Tensor, s_next: Tensor) -> Tensor:
        self._check_finite(
            **{
                f"observation {self.observation_keys} at time t": s_t,
                f"action {self.action_key!r}": a_t,
                f"observation {self.observation_keys} at time t+1": s_next,
            }
        )
        dtype = self.icm.encoder[0].weight.dtype
        with torch.no_grad():
            error = self.icm.forward_error(
                s_t.to(dtype), a_t.to(dtype), s_next.to(dtype)
            )
        return 0.5 * self.eta * error

    def _intrinsic_step(self, tensordict, next_tensordict) -> Tensor:
        return self._rewards(
            self._features(tensordict, "root"),
            self._action(tensordict),
            self._features(next_tensordict, "next"),
        )

    def _state_batch_shape(self) -> torch.Size | None:
        return None  # no per-env state

    def _reset_state(self, reset: Tensor) -> None:
        pass  # never called: _state_batch_shape is None

    def _intrinsic_trajectory(self, tensordict, next_tensordict) -> Tensor:
        return self._intrinsic_step(tensordict, next_tensordict)


class ICMLoss(LossModule):
    r"""Trains ICM's networks: :math:`(1 - \beta) L_I + \beta L_F`.

    Reads ``observation``, ``action`` and ``("next", "observation")`` of a
    batch of transitions (any batch shape) and returns ``loss_icm_inverse``
    (:math:`(1 - \beta) L_I`) and ``loss_icm_forward`` (:math:`\beta L_F`);
    sum them with the algorithm's own losses or step them on their own
    optimiser. :math:`L_F` is half the mean squared feature error (the
    transform's reward without :math:`\eta`); :math:`L_I` the cross-entropy
    against the taken action for a discrete ``icm``, the mean squared error
    otherwise.

    Args:
        icm (ICMModule): the networks, shared with :class:`ICMTransform`.

    Keyword Args:
        beta (float): the forward loss's weight, in ``(0, 1)``. Defaults to 0.2
            (the paper's).
        observation_key (NestedKey): the observation. Defaults to
            ``"observation"`` (and ``("next", observation_key)``).
        action_key (NestedKey): the action. Defaults to ``"action"``.

    Examples:
        >>> icm = ICMModule(3, 2)
        >>> batch = TensorDict(
        ...     observation=torch.randn(8, 3), action=torch.rand(8, 2),
        ...     next=TensorDict(observation=torch.randn(8, 3), batch_size=[8]),
        ...     batch_size=[8],
        ... )
        >>> losses = ICMLoss(icm)(batch)
        >>> sorted(losses.keys())
        ['loss_icm_forward', 'loss_icm_inverse']
    """

    out_keys = ["loss_icm_forward", "loss_icm_inverse"]

    def __init__(
        self,
        icm: ICMModule,
        *,
        beta: float = 0.2,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not isinstance(icm, ICMModule):
            raise TypeError(f"icm must be an ICMModule, got {type(icm).__name__}.")
        if isinstance(beta, bool) or not isinstance(beta, Real) or not (0 < beta < 1):
            raise ValueError(f"beta must be in (0, 1), got {beta!r}.")
        self.icm = icm
        self.beta = float(beta)
        self.observation_key = observation_key
        self.action_key = action_key

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        dtype = self.icm.encoder[0].weight.dtype
        s_t = tensordict.get(self.observation_key).to(dtype)
        s_next = tensordict.get(("next", self.observation_key)).to(dtype)
        action = tensordict.get(self.action_key).to(dtype)
        s_t, s_next = s_t.flatten(0, -2), s_next.flatten(0, -2)
        action = action.reshape(s_t.shape[0], -1)
        phi, phi_next = self.icm.encoder(s_t), self.icm.encoder(s_next)
        predicted = self.icm.predict_next_features(phi, action)
        loss_forward = 0.5 * (predicted - phi_next).square().sum(-1).mean()
        action_out = self.icm.inverse_model(torch.cat([phi, phi_next], -1))
        if self.icm.discrete:
            loss_inverse = nn.functional.cross_entropy(action_out, action.argmax(-1))
        else:
            loss_inverse = (action_out - action).square().mean()
        return TensorDict(
            loss_icm_forward=self.beta * loss_forward,
            loss_icm_inverse=(1.0 - self.beta) * loss_inverse,
        )
