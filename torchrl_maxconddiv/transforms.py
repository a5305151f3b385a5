"""TorchRL transforms: the MaxCondDiv intrinsic reward, the paper's rounding noise."""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Sequence
from numbers import Real
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform, UnaryTransform
from torchrl.envs.transforms.utils import _get_reset

from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv.batched import Carry, trajectory_ccsd
from torchrl_maxconddiv.functional import ccsd, joint_csd
from torchrl_maxconddiv.window import window_divergence

__all__ = ["MaxCondDivPostProc", "MaxCondDivTransform", "RoundTransform"]

_DIVERGENCES = {"conditional": ccsd, "joint": joint_csd}


# (numpy has no bfloat16)
_NUMPY_FLOATS = {torch.float32: np.float32, torch.float64: np.float64}


def _all_finite(t: Tensor) -> bool:
    if t.device.type == "cpu" and not t.requires_grad and t.dtype in _NUMPY_FLOATS:
        return bool(np.isfinite(t.numpy()).all())  # ~10x cheaper than torch here
    return bool(torch.isfinite(t).all())


def _get(tensordict: TensorDictBase, key: NestedKey, default=None):
    """``tensordict.get(key, default)``, by the string lookup for a string key.

    The per-step path reads five entries and writes one; the public ``get`` and
    ``set`` first work out the key's form. TorchRL's own step helpers
    (``torchrl.envs.utils``) call the string methods directly, as here.
    """
    if type(key) is str:
        return tensordict._get_str(key, default)
    return tensordict.get(key, default)


def _set(tensordict: TensorDictBase, key: NestedKey, value: Tensor) -> None:
    """``tensordict.set(key, value)`` (validated as ``set`` does), see :func:`_get`."""
    if type(key) is str:
        tensordict._set_str(key, value, inplace=False, validated=False)
    else:
        tensordict.set(key, value)


# dtypes the CPU kernel's gather reads as they are (others, e.g. bfloat16 or a
# bool one-hot, are cast to float64 first)
_GATHERED = (torch.float64, torch.float32, torch.int64, torch.int32, torch.uint8)


@functools.cache
def _compiled_step():
    """The incremental step through torch.compile, built once per process."""
    return torch.compile(inc.step, dynamic=False)


class MaxCondDivTransform(Transform):
    r"""Writes the MaxCondDiv intrinsic reward (conditional CS divergence) at each step.

    For each env of the batch the transform keeps the current episode's last
    ``2 * tau`` transitions :math:`(s_t, a_t, s_{t+1})`. At every step it

    1. appends the new transition (dropping the oldest one beyond ``2 * tau``);
    2. writes to ``("next", "intrinsic_reward")`` the divergence between the
       window's *former* part (its oldest :math:`\lfloor n/2 \rfloor`
       transitions) and its *current* part (the rest), or 0 while the window
       holds fewer than two transitions; with the default ``divergence`` this is
       :func:`~torchrl_maxconddiv.ccsd` with :math:`x = (s_t, a_t)` and
       :math:`y = s_{t+1}` (natural log, Gaussian kernels of width ``sigma``);
    3. empties the window of every env whose episode ended (``done``) at this
       step. A reset empties the windows it resets and leaves the others alone.

    Reference: "Maximum Conditional Divergence" exploration (MaxCondDiv),
    Section 3 and Proposition 2.

    The window is state *owned by the transform* (buffers reset by mask, the
    idiom of :class:`~torchrl.envs.CatFrames`), not carried in the TensorDict:
    so nothing window-sized is ever written into a rollout or a collected batch,
    and the state is saved by :meth:`state_dict`. One instance serves one env
    (of any batch size); inside a :class:`~torchrl.envs.ParallelEnv`, each worker
    has its own copy. ``docs/transform.md`` explains the choice.

    Args:
        tau: half the window length (``2 * tau`` transitions are kept), ``>= 1``.
        sigma: Gaussian kernel width on :math:`x` (and :math:`y`), ``> 0``.

    Keyword Args:
        sigma_y: kernel width on :math:`y = s_{t+1}`; defaults to ``sigma``.
        observation_keys: key or keys of the state :math:`s`; several keys are
            flattened and concatenated in the given order. Must hold floating
            tensors. Default ``"observation"``.
        action_key: key of the action :math:`a_t`, cast to float and flattened
            (one-hot actions stay one-hot). Default ``"action"``.
        out_key: where the intrinsic reward goes, under ``"next"``. Default
            ``"intrinsic_reward"``.
        reward_key: the env's reward key. Default ``"reward"``.
        replace_reward: if ``True``, ``reward_key`` receives the intrinsic reward
            (reward-free training) and the env's reward is kept under
            ``extrinsic_reward_key`` for logging.
        beta: if given, ``reward_key`` receives :math:`r_E + \beta r_I` (the
            paper's eq. 8) and the env's reward is kept under
            ``extrinsic_reward_key``. Exclusive with ``replace_reward``.
        extrinsic_reward_key: see ``replace_reward`` and ``beta``. Default
            ``"extrinsic_reward"``.
        done_key: the end-of-episode flag. Default ``"done"``.
        reset_key: the reset key, inferred from the parent env when ``None``.
        divergence: ``"conditional"`` (MaxCondDiv, default) or ``"joint"``
            (the MaxJDiv ablation, :func:`~torchrl_maxconddiv.joint_csd`).
        method: ``"incremental"`` (default for the conditional divergence):
            O(tau d) per env and step by updating row sums
            (:mod:`torchrl_maxconddiv.incremental`; on CPU one compiled kernel,
            elsewhere torch ops), equal to the exact estimator to ~1e-9
            relative; ``"exact"``: recompute the estimator on every window,
            O(tau^2 d) (the only choice for ``divergence="joint"``).
        compile: run the torch-ops incremental step through
            :func:`torch.compile` (for GPUs; on CPU the default kernel is
            faster, see ``results/benchmarks``). Default ``False``.

    A non-finite value in an observation or an action raises a
    :class:`ValueError` naming the key, before any state is changed.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     GymEnv("MountainCar-v0"), MaxCondDivTransform(tau=200, sigma=0.1)
        ... )
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(5)
        >>> rollout["next", "intrinsic_reward"].shape
        torch.Size([5, 1])
        >>> float(rollout["next", "intrinsic_reward"][0])
        0.0
        >>> bool((rollout["next", "intrinsic_reward"][1:] != 0).all())
        True
    """

    def __init__(
        self,
        tau: int,
        sigma: float = 1.0,
        *,
        sigma_y: float | None = None,
        observation_keys: NestedKey | Sequence[NestedKey] = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey = "intrinsic_reward",
        reward_key: NestedKey = "reward",
        replace_reward: bool = False,
        beta: float | None = None,
        extrinsic_reward_key: NestedKey = "extrinsic_reward",
        done_key: NestedKey = "done",
        reset_key: NestedKey | None = None,
        divergence: Literal["conditional", "joint"] = "conditional",
        method: Literal["incremental", "exact"] | None = None,
        compile: bool = False,
    ) -> None:
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 1:
            raise ValueError(f"tau must be an integer >= 1, got {tau!r}.")
        for name, value in (("sigma", sigma), ("sigma_y", sigma_y)):
            if value is None and name == "sigma_y":
                continue
            if isinstance(value, bool) or not isinstance(value, Real):
                raise ValueError(f"{name} must be a real number > 0, got {value!r}.")
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}.")
        if divergence not in _DIVERGENCES:
            raise ValueError(
                f"divergence must be one of {sorted(_DIVERGENCES)}, got {divergence!r}."
            )
        if beta is not None and replace_reward:
            raise ValueError("beta and replace_reward=True are exclusive: choose one.")
        if beta is not None and not (isinstance(beta, Real) and math.isfinite(beta)):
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
        self.tau = tau
        self.sigma = float(sigma)
        self.sigma_y = self.sigma if sigma_y is None else float(sigma_y)
        self.divergence = divergence
        self._reset_key = None if reset_key is None else unravel_key(reset_key)
        if method is None:
            method = "incremental" if divergence == "conditional" else "exact"
        if method not in ("incremental", "exact"):
            raise ValueError(
                f"method must be 'incremental' or 'exact', got {method!r}."
            )
        if method == "incremental" and divergence != "conditional":
            raise ValueError(
                "method='incremental' computes the conditional divergence only; "
                "use method='exact' with divergence='joint'."
            )
        self.method = method
        self.compile = bool(compile)
        # Lazily shaped at the first step (see _state): the ring-buffer window
        # [*batch, d, 2 tau] (coordinate-major), its length and start [*batch],
        # and the row sums [*batch, 4, 2 tau] of the incremental estimator.
        for name in self._STATE:
            dtype = torch.long if name in ("_window_len", "_window_start") else None
            self.register_buffer(name, torch.zeros(0, dtype=dtype))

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
                "to MaxCondDivTransform."
            )
        return reset_keys[0]

    # ----------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.observation_keys:
            if key not in observation_spec.keys(True, True):
                raise KeyError(
                    f"MaxCondDivTransform: observation key {key!r} is not in the "
                    f"env's observation spec (keys: "
                    f"{list(observation_spec.keys(True, True))}). Set observation_keys."
                )
            dtype = observation_spec[key].dtype
            if dtype is not None and not dtype.is_floating_point:
                raise ValueError(
                    f"MaxCondDivTransform: observation {key!r} has dtype {dtype}; the "
                    "kernel estimator needs floating observations. Cast them first, "
                    "e.g. with torchrl.envs.DTypeCastTransform."
                )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        if self.reward_key in reward_spec.keys(True, True):
            ref = reward_spec[self.reward_key]
            shape, device, dtype = ref.shape, ref.device, ref.dtype
        elif self.mixes_reward:
            raise KeyError(
                f"MaxCondDivTransform: reward key {self.reward_key!r} is not in the "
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

    # ----------------------------------------------------------------- state
    def _features(self, tensordict: TensorDictBase, where: str) -> Tensor:
        nb = tensordict.batch_dims
        parts = []
        for key in self.in_keys:
            value = _get(tensordict, key)
            if value is None:
                raise KeyError(
                    f"MaxCondDivTransform: observation key {key!r} not found in the "
                    f"{where} tensordict (keys: {list(tensordict.keys(True, True))})."
                )
            if not value.is_floating_point():
                raise ValueError(
                    f"MaxCondDivTransform: observation {key!r} has dtype "
                    f"{value.dtype}; "
                    "floating observations are required (cast them first, e.g. with "
                    "torchrl.envs.DTypeCastTransform)."
                )
            flat = value.dim() == nb + 1
            parts.append(value if flat else value.reshape(*value.shape[:nb], -1))
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]

    def _action(self, tensordict: TensorDictBase) -> Tensor:
        action = _get(tensordict, self.action_key)
        if action is None:
            raise KeyError(
                f"MaxCondDivTransform: action key {self.action_key!r} not found in "
                "the step's input tensordict (keys: "
                f"{list(tensordict.keys(True, True))}). Set action_key."
            )
        nb = tensordict.batch_dims
        return (
            action if action.dim() == nb + 1 else action.reshape(*action.shape[:nb], -1)
        )

    def _parts(self, tensordict, next_tensordict) -> tuple[Tensor, Tensor, Tensor]:
        """``(s_t, a_t, s_{t+1})``, each ``[*batch, .]``, as the tensordicts hold."""
        return (
            self._features(tensordict, "root"),
            self._action(tensordict),
            self._features(next_tensordict, "next"),
        )

    def _transitions(self, s_t: Tensor, a_t: Tensor, s_next: Tensor) -> Tensor:
        """``z = (s_t, a_t, s_{t+1})`` in the observations' dtype, checked finite."""
        a_t = a_t.to(s_t.dtype)
        z = torch.cat([s_t, a_t, s_next], -1)
        if not _all_finite(z):
            self._raise_nonfinite(s_t, a_t, s_next)
        return z, s_t.shape[-1] + a_t.shape[-1]

    def _raise_nonfinite(self, s_t: Tensor, a_t: Tensor, s_next: Tensor):
        if not torch.isfinite(a_t).all():
            where = f"action {self.action_key!r}"
        elif not torch.isfinite(s_t).all():
            where = f"observation {self.observation_keys} at time t"
        else:
            where = f"observation {self.observation_keys} at time t+1"
        raise ValueError(
            f"MaxCondDivTransform: non-finite value (NaN or inf) in the {where}; "
            "the intrinsic reward cannot be computed. The window was left unchanged."
        )

    # buffer name of each field of incremental.SlidingState, in field order
    _STATE = tuple(
        {
            "window": "_window",
            "anchor": "_window_anchor",
            "sqnorm": "_window_sqnorm",
            "start": "_window_start",
            "length": "_window_len",
            "mant": "_row_mant",
            "scale": "_row_scale",
            "err": "_row_err",
        }[field]
        for field in inc.SlidingState._fields
    )

    def _state(
        self, dim: int, device: torch.device, batch_shape: torch.Size
    ) -> tuple[inc.SlidingState, inc.KernelStepper | None]:
        """The window state as ``[N, ...]`` views of the buffers, and the CPU
        kernel bound to them (``None`` off CPU or with ``compile``).

        Created on first use, cached while the buffers are the same tensors.
        Steps update the buffers in place; the first step of an instance on its
        buffers (after a ``clone()``, which shares them, a load or a reshape)
        gives it its own copies, so that no other transform sees them change.
        """
        cached = self.__dict__.get("_flat_state")
        if (
            cached is not None
            and cached[3] == (batch_shape, dim)
            and self._owns_buffers(cached)
        ):
            return cached[2]
        width = 2 * self.tau
        shape = torch.Size((*batch_shape, dim, width))
        if self._window.shape != shape:
            if self._window_len.any():
                raise RuntimeError(
                    "MaxCondDivTransform holds windows shaped "
                    f"{tuple(self._window.shape)} but this step needs {tuple(shape)}: "
                    "one instance serves one env of a fixed batch size and "
                    "observation size. Build one transform per env, or call "
                    "reset_window() first."
                )
            # nothing is held yet (or every window is empty): (re)shape freely
            fresh = inc.init_state(batch_shape.numel(), width, dim, device=device)
            for name, value in zip(self._STATE, fresh, strict=True):
                setattr(self, name, value.reshape((*batch_shape, *value.shape[1:])))
        elif self._owns_buffers():
            return self.__dict__["_flat_state"][2]
        for name in self._STATE:
            setattr(self, name, self._buffers[name].clone())
        buffers = tuple(self._buffers[name] for name in self._STATE)
        n = batch_shape.numel()
        flat = inc.SlidingState(
            *(b.reshape(n, *b.shape[len(batch_shape) :]) for b in buffers)
        )
        stepper = None
        if inc._kernel_applies(flat) and not self.compile:
            stepper = inc.KernelStepper(flat)
        self.__dict__["_flat_state"] = (
            id(self),
            buffers,
            (flat, stepper),
            (batch_shape, dim),
        )
        return flat, stepper

    def _owns_buffers(self, cached: tuple | None = None) -> bool:
        """Whether the cached views are of this instance's current buffers."""
        if cached is None:
            cached = self.__dict__.get("_flat_state")
        return (
            cached is not None
            and cached[0] == id(self)  # copies and pickles drop or fail this
            and all(map(operator.is_, cached[1], map(self._buffers.get, self._STATE)))
        )

    @staticmethod
    def _store(state: inc.SlidingState, held: inc.SlidingState) -> None:
        """Writes the fields of ``state`` not updated in place into ``held``."""
        for new, old in zip(state, held, strict=True):
            if new is not old:
                old.copy_(new)

    def __getstate__(self):
        # the cached views and kernel are rebuilt from the buffers of a copy
        state = super().__getstate__()
        state.pop("_flat_state", None)
        return state

    def reset_window(self) -> None:
        """Forgets every window, and its shape (e.g. before reuse on another env)."""
        for name in self._STATE:
            setattr(self, name, getattr(self, name).new_zeros(0))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The buffers are shaped lazily: take the saved shapes before loading.
        for name in self._STATE:
            value = state_dict.get(prefix + name)
            if isinstance(value, Tensor):
                current = getattr(self, name)
                setattr(self, name, current.new_empty(value.shape, dtype=value.dtype))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------ the update
    def _advance(
        self,
        state: inc.SlidingState,
        z: Tensor,
        x_dim: int,
        done: Tensor,
        step_mask: Tensor | None,
        stepper: inc.KernelStepper | None = None,
    ) -> tuple[inc.SlidingState, Tensor]:
        """One step for ``N`` envs: push, divergence, empty on done, in place.

        ``stepper``, if given, is the CPU kernel bound to ``state``.
        """
        n = state.length.numel()
        mask = None if step_mask is None else step_mask.reshape(n, -1).any(-1)
        if self.compile:
            state, reward = _compiled_step()(
                state, z.reshape(n, -1), x_dim, self.sigma, self.sigma_y, step_mask=mask
            )
        elif stepper is not None:
            reward = stepper(
                z.reshape(n, -1), x_dim, self.sigma, self.sigma_y, step_mask=mask
            )
        else:  # in place: the buffers are this step's own, nobody else reads them
            state, reward = inc.step(
                state,
                z.reshape(n, -1),
                x_dim,
                self.sigma,
                self.sigma_y,
                step_mask=mask,
                inplace=True,
            )
        if self.method == "exact":
            window, lengths = inc.window_view(state)
            if mask is not None:
                lengths = torch.where(mask, lengths, torch.zeros_like(lengths))
            reward = window_divergence(
                window,
                lengths,
                x_dim,
                _DIVERGENCES[self.divergence],
                sigma=self.sigma,
                sigma_y=self.sigma_y,
            )
        ended = done.reshape(n, -1).any(-1)
        if mask is not None:
            ended = ended & mask
        if not _all_finite(reward):  # finite inputs never get here
            self._raise_nonfinite_reward()
        return inc.end_episodes(state, ended, inplace=True), reward

    @staticmethod
    def _raise_nonfinite_reward():
        raise RuntimeError(
            "MaxCondDivTransform computed a non-finite intrinsic reward from "
            "finite inputs; please report this with the window that produced it."
        )

    def _done(self, next_tensordict: TensorDictBase) -> Tensor:
        done = _get(next_tensordict, self.done_key)
        if done is None:
            raise KeyError(
                f"MaxCondDivTransform: done key {self.done_key!r} not found in the "
                "next tensordict. Set done_key."
            )
        return done

    def _write(
        self, next_tensordict: TensorDictBase, reward: Tensor | np.ndarray
    ) -> TensorDictBase:
        """Writes ``reward`` (``[*batch]``, or the kernel's flat float64 array)
        under ``out_key``, shaped and typed as the env's reward."""
        extrinsic = _get(next_tensordict, self.reward_key)
        is_array = isinstance(reward, np.ndarray)  # (numpy: cheaper on a few values)
        size = reward.size if is_array else reward.numel()
        if extrinsic is not None and extrinsic.numel() == size:
            shape = extrinsic.shape
            dtype = extrinsic.dtype if extrinsic.is_floating_point() else torch.float32
        else:
            shape = (*next_tensordict.batch_size, 1)
            dtype = torch.float32
        if is_array:
            if dtype in _NUMPY_FLOATS:
                reward = reward.reshape(shape).astype(_NUMPY_FLOATS[dtype], copy=False)
                intrinsic = torch.from_numpy(reward)
            else:
                intrinsic = torch.from_numpy(reward).reshape(shape).to(dtype)
        else:
            intrinsic = reward.reshape(shape).to(dtype)
        _set(next_tensordict, self.out_key, intrinsic)
        if self.mixes_reward:
            if extrinsic is None:
                raise KeyError(
                    f"MaxCondDivTransform: reward key {self.reward_key!r} not found in "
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
        batch_shape = next_tensordict.batch_size
        parts = self._parts(tensordict, next_tensordict)
        dim = sum(p.shape[-1] for p in parts)
        held, stepper = self._state(dim, parts[0].device, batch_shape)
        if self.method == "incremental":
            reward = self._kernel_step(
                stepper, *parts, tensordict, next_tensordict, batch_shape
            )
            if reward is not None:
                return self._write(next_tensordict, reward)
        z, x_dim = self._transitions(*parts)
        state, reward = self._advance(
            held,
            z,
            x_dim,
            self._done(next_tensordict),
            tensordict.get("_step", None),
            stepper,
        )
        self._store(state, held)
        return self._write(next_tensordict, reward.reshape(batch_shape))

    def _kernel_step(
        self,
        stepper: inc.KernelStepper | None,
        s_t: Tensor,
        a_t: Tensor,
        s_next: Tensor,
        tensordict: TensorDictBase,
        next_tensordict: TensorDictBase,
        batch_shape: torch.Size,
    ) -> np.ndarray | None:
        """The step on the CPU kernel straight from the tensordicts' tensors (no
        cat, cast or torch bookkeeping per step): the rewards, flat float64;
        ``None`` without a kernel (a state off CPU, or ``compile``): the
        general path then."""
        if stepper is None:
            return None
        done = self._done(next_tensordict)
        mask = _get(tensordict, "_step")
        if len(batch_shape) != 1:
            n = batch_shape.numel()
            s_t, a_t, s_next = (t.reshape(n, -1) for t in (s_t, a_t, s_next))
        if any(t.dtype not in _GATHERED for t in (s_t, a_t, s_next)):
            s_t, a_t, s_next = (
                t if t.dtype in _GATHERED else t.to(torch.float64)
                for t in (s_t, a_t, s_next)
            )
        reward = stepper.step_transitions(
            s_t, a_t, s_next, self.sigma, self.sigma_y, ended=done, step_mask=mask
        )
        if reward is None:
            self._raise_nonfinite(s_t, a_t, s_next)
        return reward

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if self._window_len.numel():
            if tensordict is None:
                reset = torch.ones_like(self._window_len, dtype=torch.bool)
            else:
                reset = _get_reset(self.reset_key, tensordict)
                if reset.numel() != self._window_len.numel():
                    if not reset.all():
                        raise RuntimeError(
                            "MaxCondDivTransform: partial reset of shape "
                            f"{tuple(reset.shape)} for windows of batch shape "
                            f"{tuple(self._window_len.shape)}."
                        )
                    reset = torch.ones_like(self._window_len, dtype=torch.bool)
                reset = reset.reshape(self._window_len.shape).to(
                    self._window_len.device
                )
            if self._owns_buffers():  # in place: the step's cached views stay
                self._window_len.masked_fill_(reset, 0)
            else:
                self._window_len = torch.where(
                    reset, torch.zeros_like(self._window_len), self._window_len
                )
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Intrinsic rewards for a trajectory batch ``[..., T]`` (last dim = time).

        Each row of the batch starts with an empty window and gets, at every step,
        exactly the reward the env-side transform would give (windows emptied
        where ``done``), all steps at once (:mod:`torchrl_maxconddiv.batched`).
        The env-side state is not touched. Use it on trajectories that start at
        an episode start, e.g. as a replay-buffer transform; to carry windows
        across consecutive collector batches use :class:`MaxCondDivPostProc`.
        """
        z, x_dim, done, next_td = self._trajectory_inputs(tensordict)
        reward, _ = self._trajectory_rewards(z, done, x_dim, None)
        self._write(next_td, reward.reshape(tensordict.batch_size))
        return tensordict

    def _trajectory_inputs(self, tensordict: TensorDictBase):
        if tensordict.batch_dims < 1:
            raise ValueError(
                f"{type(self).__name__} needs a tensordict with a time dimension "
                f"(batch_size [..., T]), got {tuple(tensordict.batch_size)}."
            )
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(f"{type(self).__name__} needs a 'next' sub-tensordict.")
        z, x_dim = self._transitions(*self._parts(tensordict, next_td))
        n = tensordict.batch_size[:-1].numel()
        t_len = tensordict.batch_size[-1]
        done = self._done(next_td).reshape(n, t_len, -1).any(-1)
        return z.reshape(n, t_len, -1), x_dim, done, next_td

    def _trajectory_rewards(
        self, z: Tensor, done: Tensor, x_dim: int, carry: Carry | None
    ) -> tuple[Tensor, Carry | None]:
        if self.divergence == "conditional":
            return trajectory_ccsd(
                z, done, x_dim, self.tau, self.sigma, self.sigma_y, carry=carry
            )
        state = inc.init_state(z.shape[0], 2 * self.tau, z.shape[-1], device=z.device)
        rewards = []
        for t in range(z.shape[1]):
            state, reward = self._advance(state, z[:, t], x_dim, done[:, t], None)
            rewards.append(reward)
        return torch.stack(rewards, -1), None

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(tau={self.tau}, sigma={self.sigma}, "
            f"sigma_y={self.sigma_y}, observation_keys={self.observation_keys}, "
            f"action_key={self.action_key!r}, out_key={self.out_key!r}, "
            f"divergence={self.divergence!r})"
        )


class MaxCondDivPostProc(MaxCondDivTransform):
    """MaxCondDiv rewards computed on collected batches instead of at each step.

    Give it to a collector as ``postproc``, with an env that does *not* carry a
    :class:`MaxCondDivTransform`: each batch ``[B, T]`` (``B`` envs, ``T`` steps)
    gets, at every step, exactly the reward the env-side transform would have
    written, computed per batch (see ``path``). Each env's window is carried
    from one batch to the next, so consecutive batches of the same envs must
    come in order (``Collector``, or ``MultiSyncCollector`` with
    ``cat_results="stack"``). The carry is module state: it is saved by
    :meth:`state_dict`; :meth:`reset_carry` forgets it.

    Arguments are those of :class:`MaxCondDivTransform` (conditional divergence
    only), and ``path``: ``"batched"`` (all steps at once, carrying the last
    ``2 tau - 1`` transitions), ``"incremental"`` (the env-side transform's
    update stepped over the batch's time dimension, carrying the window state;
    on CPU this is the compiled kernel, hundreds of times faster than
    ``"batched"`` there) or ``"auto"`` (default: incremental on CPU, batched
    elsewhere). Both give the same rewards; each keeps its own carry. The policy
    does not see the intrinsic reward during collection, which on-policy
    algorithms (PPO) do not need.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import GymEnv
        >>> postproc = MaxCondDivPostProc(tau=50, sigma=1.0)
        >>> collector = Collector(
        ...     GymEnv("Pendulum-v1"), None, frames_per_batch=64, total_frames=128,
        ...     postproc=postproc,
        ... )
        >>> [batch["next", "intrinsic_reward"].shape for batch in collector]
        [torch.Size([64, 1]), torch.Size([64, 1])]
        >>> collector.shutdown()
    """

    def __init__(
        self,
        tau: int,
        sigma: float = 1.0,
        *,
        path: Literal["auto", "batched", "incremental"] = "auto",
        **kwargs,
    ) -> None:
        if kwargs.get("divergence", "conditional") != "conditional":
            raise ValueError("MaxCondDivPostProc supports divergence='conditional'.")
        if path not in ("auto", "batched", "incremental"):
            raise ValueError(
                f"path must be 'auto', 'batched' or 'incremental', got {path!r}."
            )
        super().__init__(tau, sigma, **kwargs)
        self.path = path
        self.register_buffer("_carry_history", torch.zeros(0))
        self.register_buffer("_carry_len", torch.zeros(0, dtype=torch.long))

    def reset_carry(self) -> None:
        """Forgets the carried windows: the next batch starts every env afresh."""
        self._carry_history = self._carry_history.new_zeros(0)
        self._carry_len = self._carry_len.new_zeros(0)
        self.reset_window()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("_carry_history", "_carry_len"):
            value = state_dict.get(prefix + name)
            if isinstance(value, Tensor):
                current = getattr(self, name)
                setattr(self, name, current.new_empty(value.shape, dtype=value.dtype))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, x_dim, done, next_td = self._trajectory_inputs(tensordict)
        path = self.path
        if path == "auto":
            path = "incremental" if z.device.type == "cpu" else "batched"
        if path == "incremental":
            reward = self._stepped_rewards(z, done, x_dim)
        else:
            reward = self._batched_rewards(z, done, x_dim)
        self._write(next_td, reward.reshape(tensordict.batch_size))
        return tensordict

    def _mismatch(self, held: int, n_rows: int) -> RuntimeError:
        return RuntimeError(
            f"MaxCondDivPostProc carries windows for {held} envs but got a batch "
            f"of {n_rows}: feed batches of the same envs, or call reset_carry() "
            "first."
        )

    def _stepped_rewards(self, z: Tensor, done: Tensor, x_dim: int) -> Tensor:
        """The env-side update over the time dimension, on the window buffers."""
        n_rows = z.shape[0]
        if self._window_len.shape != (n_rows,) and self._window_len.any():
            raise self._mismatch(self._window_len.numel(), n_rows)
        batch_shape = torch.Size([n_rows])
        held, stepper = self._state(z.shape[-1], z.device, batch_shape)
        if stepper is not None and self.method == "incremental":
            reward = stepper.step_trajectory(z, x_dim, self.sigma, self.sigma_y, done)
            return torch.from_numpy(reward)
        state, rewards = held, []
        for t in range(z.shape[1]):
            state, reward = self._advance(
                state, z[:, t], x_dim, done[:, t], None, stepper
            )
            rewards.append(reward)
        self._store(state, held)
        return torch.stack(rewards, -1)

    def _batched_rewards(self, z: Tensor, done: Tensor, x_dim: int) -> Tensor:
        n_rows, dim = z.shape[0], z.shape[-1]
        carry = None
        if self._carry_history.shape == (n_rows, 2 * self.tau - 1, dim):
            carry = Carry(self._carry_history, self._carry_len)
        elif self._carry_len.any():
            raise self._mismatch(self._carry_len.numel(), n_rows)
        reward, carry = self._trajectory_rewards(z, done, x_dim, carry)
        self._carry_history, self._carry_len = carry
        return reward


def _round(value: Tensor, decimals: int) -> Tensor:
    if not value.is_floating_point():
        return value
    return torch.round(value, decimals=decimals)


class RoundTransform(UnaryTransform):
    """Rounds observations (forward) and actions (inverse) to ``decimals`` places.

    The paper's observation noise: "rounding state and action values to two
    decimal places". Observations are rounded in the data the agent sees; actions
    are rounded on their way to the env (the policy's own action is what the
    rollout records). The specs, bounds included, are left as they are. Put it
    *before* :class:`MaxCondDivTransform` so that the window holds rounded values.
    Integer tensors pass through unchanged.

    Args:
        decimals: number of decimal places. Default 2.

    Keyword Args:
        observation_keys: keys rounded on the way out. Default ``["observation"]``.
        action_keys: keys rounded on the way in. Default ``["action"]``; pass
            ``[]`` for discrete actions.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), RoundTransform(2))
        >>> obs = env.reset(seed=0)["observation"]
        >>> bool(((obs * 100).round() - obs * 100).abs().max() < 1e-3)
        True
    """

    def __init__(
        self,
        decimals: int = 2,
        *,
        observation_keys: Sequence[NestedKey] | None = None,
        action_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if isinstance(decimals, bool) or not isinstance(decimals, int):
            raise ValueError(f"decimals must be an integer, got {decimals!r}.")
        observation_keys = (
            ["observation"] if observation_keys is None else list(observation_keys)
        )
        action_keys = ["action"] if action_keys is None else list(action_keys)
        fn = functools.partial(_round, decimals=decimals)
        super().__init__(
            in_keys=observation_keys,
            out_keys=observation_keys,
            in_keys_inv=action_keys,
            out_keys_inv=action_keys,
            fn=fn,
        )
        self.decimals = decimals

    # Rounding keeps shape, dtype and (for bounds that are multiples of
    # 10**-decimals, as in every env used here) the bounds: keep the specs as they
    # are. UnaryTransform would rebuild them from zeros and drop the bounds.
    def transform_output_spec(self, output_spec: Composite) -> Composite:
        return output_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        return input_spec
