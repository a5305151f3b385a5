r"""The contract every intrinsic-reward transform of the package follows.

:class:`IntrinsicRewardTransform` owns what is the same for every exploration
reward: the keys it reads (observations, action, done, reset) and writes
(``("next", out_key)``, and ``reward_key`` / ``extrinsic_reward_key`` when it
replaces or mixes the env's reward), the specs it declares, the checks on its
inputs, the reward modes, and the per-env reset of its state. A subclass
computes the reward itself, in three hooks:

- :meth:`~IntrinsicRewardTransform._intrinsic_step`: the env-side step, one
  reward per env from ``(s_t, a_t, s_{t+1})``, updating the transform's state;
- :meth:`~IntrinsicRewardTransform._reset_state`: forget the state of the envs
  a reset mask names;
- :meth:`~IntrinsicRewardTransform._intrinsic_trajectory`: the rewards of a
  whole trajectory batch ``[..., T]`` from a fresh state (``forward``, the
  replay-buffer and no-env use).

So one training loop, one ``compare`` runner and one set of tests serve every
reward, and ``("next", "intrinsic_reward")`` means the same thing whichever
reward wrote it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_maxconddiv._compat import get_entry, get_reset, set_entry

__all__ = [
    "IntrinsicRewardAdapter",
    "IntrinsicRewardTransform",
    "get_entry",
    "set_entry",
]

# (numpy has no bfloat16)
NUMPY_FLOATS = {torch.float32: np.float32, torch.float64: np.float64}


def all_finite(t: Tensor) -> bool:
    """Whether every entry of ``t`` is finite (numpy's check on CPU: cheaper)."""
    if t.device.type == "cpu" and not t.requires_grad and t.dtype in NUMPY_FLOATS:
        return bool(np.isfinite(t.numpy()).all())
    return bool(torch.isfinite(t).all())


class IntrinsicRewardTransform(Transform):
    r"""Base class of the exploration rewards: keys, specs, reward modes, resets.

    The reward is written to ``("next", out_key)`` at every env step, beside the
    env's own reward; or, for reward-free training, into ``reward_key`` itself
    (``replace_reward=True``); or mixed as :math:`r_E + \beta r_I`
    (``beta``). In both latter cases the env's reward is kept under
    ``extrinsic_reward_key``.

    Keyword Args:
        observation_keys (NestedKey or sequence of NestedKey): the state
            :math:`s`; several keys are flattened and concatenated in the given
            order. Must hold floating tensors. Defaults to ``"observation"``.
        action_key (NestedKey): the action :math:`a_t`, cast to the
            observations' dtype and flattened (one-hot actions stay one-hot).
            Defaults to ``"action"``.
        out_key (NestedKey): where the intrinsic reward goes, under ``"next"``.
            Defaults to ``"intrinsic_reward"``.
        reward_key (NestedKey): the env's reward. Defaults to ``"reward"``.
        replace_reward (bool): write the intrinsic reward into ``reward_key``
            too. Defaults to ``False``.
        beta (float, optional): write :math:`r_E + \beta r_I` into
            ``reward_key``. Exclusive with ``replace_reward``. Defaults to
            ``None`` (no mixing).
        extrinsic_reward_key (NestedKey): where the env's own reward is kept
            when ``reward_key`` is rewritten. Defaults to ``"extrinsic_reward"``.
        done_key (NestedKey): the end-of-episode flag. Defaults to ``"done"``.
        reset_key (NestedKey, optional): the reset key; inferred from the
            parent env when ``None`` (the default).
    """

    #: the class name used in error messages
    _name: str = "IntrinsicRewardTransform"

    def __init__(
        self,
        *,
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
        if beta is not None and replace_reward:
            raise ValueError("beta and replace_reward=True are exclusive: choose one.")
        if beta is not None and not (
            isinstance(beta, Real)
            and not isinstance(beta, bool)
            and math.isfinite(beta)
        ):
            raise ValueError(f"beta must be a finite real number, got {beta!r}.")
        if isinstance(observation_keys, (str, tuple)):
            observation_keys = [observation_keys]
        observation_keys = [unravel_key(key) for key in observation_keys]
        if not observation_keys:
            raise ValueError("observation_keys must name at least one key.")
        if len(set(observation_keys)) != len(observation_keys):
            raise ValueError(f"observation_keys has duplicates: {observation_keys}.")
        self.action_key = unravel_key(action_key)
        self.reward_key = unravel_key(reward_key)
        self.extrinsic_reward_key = unravel_key(extrinsic_reward_key)
        self.done_key = unravel_key(done_key)
        self.replace_reward = bool(replace_reward)
        self.beta = None if beta is None else float(beta)
        out_keys = [unravel_key(out_key)]
        if self.mixes_reward:
            if self.reward_key in (out_keys[0], self.extrinsic_reward_key):
                raise ValueError(
                    "out_key and extrinsic_reward_key must differ from reward_key "
                    "when replace_reward or beta is set."
                )
            out_keys += [self.reward_key, self.extrinsic_reward_key]
        super().__init__(in_keys=observation_keys, out_keys=out_keys)
        self._reset_key = None if reset_key is None else unravel_key(reset_key)

    # ------------------------------------------------------------------ keys
    @property
    def observation_keys(self) -> list[NestedKey]:
        return list(self.in_keys)

    @property
    def out_key(self) -> NestedKey:
        return self.out_keys[0]

    @property
    def mixes_reward(self) -> bool:
        """Whether ``reward_key`` is rewritten (``replace_reward`` or ``beta``)."""
        return self.replace_reward or self.beta is not None

    @property
    def reset_key(self) -> NestedKey:
        if self._reset_key is not None:
            return self._reset_key
        reset_keys = self.parent.reset_keys if self.parent is not None else ["_reset"]
        if len(reset_keys) != 1:
            raise RuntimeError(
                f"Got {len(reset_keys)} reset keys ({reset_keys}); pass reset_key "
                f"to {self._name}."
            )
        return reset_keys[0]

    # ----------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.observation_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"{self._name}: observation key {key!r} is not in the "
                    f"env's observation spec (keys: "
                    f"{list(observation_spec.keys(True, True))}). Set observation_keys."
                )
            dtype = observation_spec[key].dtype
            if dtype is not None and not dtype.is_floating_point:
                raise ValueError(
                    f"{self._name}: observation {key!r} has dtype {dtype}; "
                    "floating observations are required. Cast them first, "
                    "e.g. with torchrl.envs.DTypeCastTransform."
                )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        if self.reward_key in reward_spec.keys(True, True):
            ref = reward_spec[self.reward_key]
            shape, device, dtype = ref.shape, ref.device, ref.dtype
        elif self.mixes_reward:
            raise KeyError(
                f"{self._name}: reward key {self.reward_key!r} is not in the "
                "env's reward spec, so it cannot be replaced or mixed. Set reward_key."
            )
        else:
            shape, device, dtype = (*reward_spec.shape, 1), reward_spec.device, None
        dtype = (
            dtype if dtype is not None and dtype.is_floating_point else torch.float32
        )
        spec = Unbounded(shape=shape, device=device, dtype=dtype)
        reward_spec[self.out_key] = spec.clone()
        if self.mixes_reward:
            reward_spec[self.extrinsic_reward_key] = reward_spec[
                self.reward_key
            ].clone()
            reward_spec[self.reward_key] = spec.clone()
        return reward_spec

    # ---------------------------------------------------------------- inputs
    def _features(self, tensordict: TensorDictBase, where: str) -> Tensor:
        """The observation keys of ``tensordict``, flattened and concatenated."""
        nb = tensordict.batch_dims
        parts = []
        for key in self.in_keys:
            value = get_entry(tensordict, key)
            if value is None:
                raise KeyError(
                    f"{self._name}: observation key {key!r} not found in the "
                    f"{where} tensordict (keys: {list(tensordict.keys(True, True))})."
                )
            if not value.is_floating_point():
                raise ValueError(
                    f"{self._name}: observation {key!r} has dtype "
                    f"{value.dtype}; "
                    "floating observations are required (cast them first, e.g. with "
                    "torchrl.envs.DTypeCastTransform)."
                )
            flat = value.dim() == nb + 1
            parts.append(value if flat else value.reshape(*value.shape[:nb], -1))
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]

    def _action(self, tensordict: TensorDictBase) -> Tensor:
        action = get_entry(tensordict, self.action_key)
        if action is None:
            raise KeyError(
                f"{self._name}: action key {self.action_key!r} not found in "
                "the step's input tensordict (keys: "
                f"{list(tensordict.keys(True, True))}). Set action_key."
            )
        nb = tensordict.batch_dims
        return (
            action if action.dim() == nb + 1 else action.reshape(*action.shape[:nb], -1)
        )

    def _done(self, next_tensordict: TensorDictBase) -> Tensor:
        done = get_entry(next_tensordict, self.done_key)
        if done is None:
            raise KeyError(
                f"{self._name}: done key {self.done_key!r} not found in the "
                "next tensordict. Set done_key."
            )
        return done

    def _check_finite(self, **named: Tensor) -> None:
        """Raises a ``ValueError`` naming the first non-finite input."""
        for where, value in named.items():
            if not all_finite(value):
                raise ValueError(
                    f"{self._name}: non-finite value (NaN or inf) in the {where}; "
                    "the intrinsic reward cannot be computed. The state was left "
                    "unchanged."
                )

    # ---------------------------------------------------------------- output
    def _write(
        self, next_tensordict: TensorDictBase, reward: Tensor | np.ndarray
    ) -> TensorDictBase:
        """Writes ``reward`` (``[*batch]``, or a flat float64 array) under
        ``out_key``, shaped and typed as the env's reward, and mixes it."""
        extrinsic = get_entry(next_tensordict, self.reward_key)
        is_array = isinstance(reward, np.ndarray)  # (numpy: cheaper on a few values)
        size = reward.size if is_array else reward.numel()
        if extrinsic is not None and extrinsic.numel() == size:
            shape = extrinsic.shape
            dtype = extrinsic.dtype if extrinsic.is_floating_point() else torch.float32
        else:
            shape = (*next_tensordict.batch_size, 1)
            dtype = torch.float32
        if is_array:
            if dtype in NUMPY_FLOATS:
                reward = reward.reshape(shape).astype(NUMPY_FLOATS[dtype], copy=False)
                intrinsic = torch.from_numpy(reward)
            else:
                intrinsic = torch.from_numpy(reward).reshape(shape).to(dtype)
        else:
            intrinsic = reward.reshape(shape).to(dtype)
        set_entry(next_tensordict, self.out_key, intrinsic)
        if self.mixes_reward:
            if extrinsic is None:
                raise KeyError(
                    f"{self._name}: reward key {self.reward_key!r} not found in "
                    "the next tensordict, so it cannot be replaced or mixed."
                )
            next_tensordict.set(self.extrinsic_reward_key, extrinsic)
            if self.replace_reward:
                mixed = intrinsic.clone()
            else:
                mixed = extrinsic.to(dtype) + self.beta * intrinsic
            next_tensordict.set(self.reward_key, mixed)
        return next_tensordict

    # ----------------------------------------------------------------- hooks
    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        reward = self._intrinsic_step(tensordict, next_tensordict)
        return self._write(next_tensordict, reward)

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch_shape = self._state_batch_shape()
        if batch_shape is None:  # nothing held yet
            return tensordict_reset
        if tensordict is None:
            reset = torch.ones(batch_shape, dtype=torch.bool)
        else:
            reset = get_reset(self.reset_key, tensordict)
            if reset.numel() != batch_shape.numel():
                if not reset.all():
                    raise RuntimeError(
                        f"{self._name}: partial reset of shape "
                        f"{tuple(reset.shape)} for state of batch shape "
                        f"{tuple(batch_shape)}."
                    )
                reset = torch.ones(batch_shape, dtype=torch.bool)
            reset = reset.reshape(batch_shape)
        self._reset_state(reset)
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Intrinsic rewards for a trajectory batch ``[..., T]`` (last dim = time).

        Each row starts from a fresh state (as at an episode start) and gets,
        at every step, the reward the env-side transform would give it. The
        env-side state is not touched. Use it on whole trajectories, e.g. as a
        replay-buffer transform.
        """
        if tensordict.batch_dims < 1:
            raise ValueError(
                f"{self._name} needs a tensordict with a time dimension "
                f"(batch_size [..., T]), got {tuple(tensordict.batch_size)}."
            )
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(f"{self._name} needs a 'next' sub-tensordict.")
        reward = self._intrinsic_trajectory(tensordict, next_td)
        self._write(next_td, reward.reshape(tensordict.batch_size))
        return tensordict

    # -------------------------------------------------- what subclasses write
    def _intrinsic_step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor | np.ndarray:
        """One reward per env (``[*batch]``) for this step; updates the state."""
        raise NotImplementedError

    def _state_batch_shape(self) -> torch.Size | None:
        """The env batch shape of the state held, ``None`` while none is held."""
        raise NotImplementedError

    def _reset_state(self, reset: Tensor) -> None:
        """Forgets the state of the envs where ``reset`` (``[*batch]``) is True."""
        raise NotImplementedError

    def _intrinsic_trajectory(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        """The rewards ``[..., T]`` of a trajectory batch, from a fresh state."""
        raise NotImplementedError


class IntrinsicRewardAdapter(IntrinsicRewardTransform):
    """Puts a TorchRL reward transform (e.g. ``RNDTransform``) on the contract.

    ``transform`` computes the reward at each step into its own key
    ``inner_key`` (which must not be ``out_key``); the adapter moves it to
    ``out_key`` and applies the reward modes, so that the wrapped reward is
    written, replaced or mixed exactly as the package's own rewards are. The
    wrapped transform is a submodule: ``train()`` / ``eval()`` and
    ``state_dict()`` reach it. It must keep no per-env state.

    Args:
        transform (Transform): reads the next observation from
            ``next_tensordict`` in its ``_step`` and writes ``inner_key`` there.
        inner_key (NestedKey): where ``transform`` writes its reward.

    Keyword Args:
        out_key, reward_key, replace_reward, beta, extrinsic_reward_key,
            done_key, reset_key: the reward contract, see
            :class:`IntrinsicRewardTransform`. ``observation_keys`` are the
            wrapped transform's ``in_keys``.

    Examples:
        >>> import torch.nn as nn
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl.envs.transforms import RNDTransform
        >>> target = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 8))
        >>> predictor = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 8))
        >>> rnd = RNDTransform(target, predictor, out_keys=["rnd_reward"])
        >>> env = TransformedEnv(
        ...     GymEnv("Pendulum-v1"),
        ...     IntrinsicRewardAdapter(rnd, "rnd_reward", replace_reward=True),
        ... )
        >>> data = env.rollout(3)
        >>> bool((data["next", "reward"] == data["next", "intrinsic_reward"]).all())
        True
    """

    _name = "IntrinsicRewardAdapter"

    def __init__(
        self,
        transform: Transform,
        inner_key: NestedKey,
        *,
        out_key: NestedKey = "intrinsic_reward",
        reward_key: NestedKey = "reward",
        replace_reward: bool = False,
        beta: float | None = None,
        extrinsic_reward_key: NestedKey = "extrinsic_reward",
        done_key: NestedKey = "done",
        reset_key: NestedKey | None = None,
    ) -> None:
        if not isinstance(transform, Transform):
            raise TypeError(
                "transform must be a torchrl Transform, got "
                f"{type(transform).__name__}."
            )
        inner_key = unravel_key(inner_key)
        if inner_key == unravel_key(out_key):
            raise ValueError("inner_key must differ from out_key.")
        super().__init__(
            observation_keys=transform.in_keys,
            out_key=out_key,
            reward_key=reward_key,
            replace_reward=replace_reward,
            beta=beta,
            extrinsic_reward_key=extrinsic_reward_key,
            done_key=done_key,
            reset_key=reset_key,
        )
        self.inner = transform
        self.inner_key = inner_key

    def _intrinsic_step(self, tensordict, next_tensordict) -> Tensor:
        states = self._features(next_tensordict, "next")
        self._check_finite(
            **{f"observation {self.observation_keys} at time t+1": states}
        )
        out = self.inner._step(tensordict, next_tensordict)
        return out.pop(self.inner_key).reshape(next_tensordict.batch_size)

    def _state_batch_shape(self) -> torch.Size | None:
        return None  # the wrapped transform keeps no per-env state

    def _reset_state(self, reset: Tensor) -> None:
        pass  # never called: _state_batch_shape is None

    def _intrinsic_trajectory(self, tensordict, next_tensordict) -> Tensor:
        return self._intrinsic_step(tensordict, next_tensordict)
