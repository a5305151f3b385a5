r"""The compute engines of the MaxCondDiv reward and the per-env window state.

A :class:`Windows` object holds the window state of ``N`` envs as one
:class:`~tensordict.TensorDict` shaped like the env batch, and the engine that
steps it, chosen once at the first step (when the device and sizes are known):

- :class:`KernelEngine`: the incremental estimator as one compiled CPU kernel
  (:mod:`torchrl_maxconddiv._cpu_kernel`), the default on CPU;
- :class:`TorchEngine`: the same estimator in torch ops
  (:func:`torchrl_maxconddiv.incremental.step`), any device;
- :class:`CompiledEngine`: the torch ops through :func:`torch.compile`;
- :class:`ExactEngine`: the window only (no row sums), and the divergence
  recomputed on each window (:func:`~torchrl_maxconddiv.window.window_divergence`),
  for every divergence.

Each engine has one :meth:`~Engine.step` (one env step of every env) and one
:meth:`~Engine.trajectory` (``T`` steps of every env). The transforms
(:mod:`torchrl_maxconddiv.transforms`) read keys, call these, and write keys.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from torchrl_maxconddiv import incremental as inc
from torchrl_maxconddiv._cpu_kernel import KernelStepper, kernel_applies
from torchrl_maxconddiv.window import (
    Split,
    check_split,
    ring_push,
    ring_view,
    window_divergence,
)

__all__ = [
    "CompiledEngine",
    "Engine",
    "ExactEngine",
    "KernelEngine",
    "TorchEngine",
    "Windows",
    "choose_engine",
]

# dtypes the CPU kernel's gather reads as they are (others, e.g. bfloat16 or a
# bool one-hot, are cast to float64 first)
_GATHERED = (torch.float64, torch.float32, torch.int64, torch.int32, torch.uint8)

#: the entries of the incremental estimator's state (incremental.SlidingState)
INCREMENTAL_ENTRIES = inc.SlidingState._fields
#: the entries the exact engine keeps: the ring-buffer window alone
EXACT_ENTRIES = ("window", "anchor", "start", "length")


@functools.cache
def _compiled_step():
    """The incremental step through torch.compile, built once per process."""
    return torch.compile(inc.step, dynamic=False)


_NUMPY = (torch.float32, torch.float64)


def _all_finite(t: Tensor) -> bool:
    # (intrinsic.all_finite, one layer down: numpy's check is cheaper on CPU)
    if t.device.type == "cpu" and not t.requires_grad and t.dtype in _NUMPY:
        return bool(np.isfinite(t.numpy()).all())
    return bool(torch.isfinite(t).all())


def _flat_mask(mask: Tensor | None, n: int) -> Tensor | None:
    return None if mask is None else mask.reshape(n, -1).any(-1)


class Engine:
    """Steps the window state of ``N`` envs; one subclass per compute path.

    Args:
        state (TensorDictBase): the flat window state ``[N]`` (views of the
            :class:`Windows` state), stepped in place.
        tau (int): half the window length.
        sigma (float): kernel width on :math:`x`.
        sigma_y (float): kernel width on :math:`y`.
    """

    #: the entries of the state this engine keeps
    entries: tuple[str, ...] = INCREMENTAL_ENTRIES

    def __init__(
        self, state: TensorDictBase, tau: int, sigma: float, sigma_y: float
    ) -> None:
        self.state = state
        self.tau, self.sigma, self.sigma_y = tau, sigma, sigma_y

    @classmethod
    def new_state(
        cls, batch_shape: torch.Size, dim: int, width: int, device
    ) -> TensorDict:
        """Empty windows ``[*batch_shape]`` of ``width`` transitions of size ``dim``."""
        fresh = inc.init_state(batch_shape.numel(), width, dim, device=device)
        return TensorDict(
            {
                name: value.reshape((*batch_shape, *value.shape[1:]))
                for name, value in zip(inc.SlidingState._fields, fresh, strict=True)
                if name in cls.entries
            },
            batch_size=batch_shape,
            device=device,
        )

    def step(
        self,
        s_t: Tensor,
        a_t: Tensor,
        s_next: Tensor,
        ended: Tensor,
        step_mask: Tensor | None,
    ) -> Tensor | np.ndarray | None:
        """One step of every env from its transition's parts (``[N, .]``).

        ``ended`` (``[N, ...]`` bool) empties the windows of the envs whose
        episode ended here, after the step; envs outside ``step_mask`` are left
        as they are and get 0. Returns the rewards ``[N]``, or ``None`` if an
        input is not finite (the state is then left as it was).
        """
        z = torch.cat([s_t, a_t.to(s_t.dtype), s_next], -1)
        if not _all_finite(z):
            return None
        return self.step_z(z, s_t.shape[-1] + a_t.shape[-1], ended, step_mask)

    def step_z(
        self, z: Tensor, x_dim: int, ended: Tensor, step_mask: Tensor | None
    ) -> Tensor:
        """:meth:`step` from the finite transitions ``z`` ``[N, d]``."""
        n = z.shape[0]
        mask = _flat_mask(step_mask, n)
        reward = self._advance(z, x_dim, mask)
        ends = ended.reshape(n, -1).any(-1)
        if mask is not None:
            ends = ends & mask
        self.state.get("length").masked_fill_(ends, 0)
        return reward

    def trajectory(self, z: Tensor, x_dim: int, done: Tensor) -> Tensor:
        """``T`` steps of every env: ``z`` ``[N, T, d]`` finite, ``done``
        ``[N, T]``; the rewards ``[N, T]``."""
        rewards = [
            self.step_z(z[:, t], x_dim, done[:, t], None) for t in range(z.shape[1])
        ]
        return torch.stack(rewards, -1)

    def _advance(self, z: Tensor, x_dim: int, mask: Tensor | None) -> Tensor:
        raise NotImplementedError

    def _sliding(self) -> inc.SlidingState:
        return inc.SlidingState(*(self.state.get(name) for name in self.entries))

    def _store(self, new: inc.SlidingState) -> None:
        for name, value in zip(self.entries, new, strict=True):
            held = self.state.get(name)
            if value is not held:
                held.copy_(value)


class TorchEngine(Engine):
    """The incremental estimator in torch ops, in place (any device)."""

    def _advance(self, z, x_dim, mask):
        new, reward = inc.step(
            self._sliding(),
            z,
            x_dim,
            self.sigma,
            self.sigma_y,
            step_mask=mask,
            inplace=True,
        )
        self._store(new)
        return reward


class CompiledEngine(Engine):
    """The incremental estimator's torch ops through :func:`torch.compile`."""

    def _advance(self, z, x_dim, mask):
        new, reward = _compiled_step()(
            self._sliding(), z, x_dim, self.sigma, self.sigma_y, step_mask=mask
        )
        self._store(new)
        return reward


class KernelEngine(Engine):
    """The incremental estimator as the compiled CPU kernel (float64 CPU state).

    Its :meth:`step` goes straight from the tensordicts' tensors to the kernel
    (one compiled pass gathers, casts and checks them; no torch bookkeeping).
    """

    def __init__(self, state, tau, sigma, sigma_y, split: Split = "halves") -> None:
        super().__init__(state, tau, sigma, sigma_y)
        self.stepper = KernelStepper(self._sliding(), two_stacks=True, split=split)

    def step(self, s_t, a_t, s_next, ended, step_mask):
        if any(t.dtype not in _GATHERED for t in (s_t, a_t, s_next)):
            s_t, a_t, s_next = (
                t if t.dtype in _GATHERED else t.to(torch.float64)
                for t in (s_t, a_t, s_next)
            )
        return self.stepper.step_transitions(
            s_t, a_t, s_next, self.sigma, self.sigma_y, ended=ended, step_mask=step_mask
        )

    def _advance(self, z, x_dim, mask):
        return self.stepper(z, x_dim, self.sigma, self.sigma_y, step_mask=mask)

    def trajectory(self, z, x_dim, done):
        reward = self.stepper.step_trajectory(z, x_dim, self.sigma, self.sigma_y, done)
        return torch.from_numpy(reward)


class ExactEngine(Engine):
    """The ring-buffer window and the divergence recomputed on each window.

    O(tau^2 d) per env and step; the only engine for divergences other than
    the conditional CS divergence, and for splits other than ``"halves"``.

    Args:
        state, tau, sigma, sigma_y: see :class:`Engine`.
        divergence (Callable): ``divergence(x_f, y_f, x_c, y_c)`` of the former
            and current parts, batched over leading dims.
        split (str): how each window is cut into former and current
            (:func:`~torchrl_maxconddiv.window.split_bounds`). Defaults to
            ``"halves"``.
    """

    entries = EXACT_ENTRIES

    def __init__(
        self,
        state,
        tau,
        sigma,
        sigma_y,
        divergence: Callable,
        split: Split = "halves",
    ) -> None:
        super().__init__(state, tau, sigma, sigma_y)
        self.divergence = divergence
        self.split = check_split(split)

    def _advance(self, z, x_dim, mask):
        window, anchor, start, length = (self.state.get(k) for k in EXACT_ENTRIES)
        ring_push(window, anchor, start, length, z, mask)
        window, lengths = ring_view(window, anchor, start, length)
        if mask is not None:
            lengths = torch.where(mask, lengths, torch.zeros_like(lengths))
        return window_divergence(
            window, lengths, x_dim, self.divergence, split=self.split
        )


def choose_engine(
    state: TensorDictBase,
    tau: int,
    sigma: float,
    sigma_y: float,
    *,
    exact: Callable | None = None,
    compile: bool = False,
    split: Split = "halves",
) -> Engine:
    """The engine for ``state`` (flat ``[N]``): :class:`ExactEngine` on
    ``exact`` (the divergence) if given, cutting windows by ``split``, else
    :class:`CompiledEngine` with ``compile``, else :class:`KernelEngine` where
    the kernel applies (float64 on CPU), else :class:`TorchEngine`. The
    incremental engines cut windows into halves; the kernel also steps
    ``split="newest"`` and ``"overlap"`` (the only incremental engine that
    does)."""
    check_split(split)
    if exact is not None:
        return ExactEngine(state, tau, sigma, sigma_y, exact, split)
    sliding = inc.SlidingState(*(state.get(name) for name in INCREMENTAL_ENTRIES))
    if split != "halves":
        if compile or not kernel_applies(sliding):
            raise ValueError(
                f"split={split!r} incremental runs on the CPU kernel only (a "
                "float64 state on the CPU, compile=False); use the exact engine "
                "(MaxCondDivTransform(method='exact')) elsewhere."
            )
        return KernelEngine(state, tau, sigma, sigma_y, split)
    if compile:
        return CompiledEngine(state, tau, sigma, sigma_y)
    if kernel_applies(sliding):
        return KernelEngine(state, tau, sigma, sigma_y)
    return TorchEngine(state, tau, sigma, sigma_y)


class Windows:
    """The window state of a batch of envs and its engine.

    ``state`` is one :class:`~tensordict.TensorDict` shaped like the env batch
    (``[*batch]``), created by :meth:`prepare` at the first step: per env, the
    ring-buffer window ``"window"`` ``[d, 2 tau]`` (transitions minus
    ``"anchor"`` ``[d]``, the episode's first transition), ``"start"`` and
    ``"length"`` of the ring, and for the incremental engines the squared norms
    ``"sqnorm"`` ``[2, 2 tau]`` and the row sums ``"mant"``, ``"scale"``,
    ``"err"`` ``[4, 2 tau]``. The engine is chosen there too, and chosen again
    only when the state is replaced (:meth:`load`, :meth:`apply`,
    :meth:`forget`).

    Args:
        tau (int): half the window length.
        sigma (float): kernel width on :math:`x`.
        sigma_y (float): kernel width on :math:`y`.

    Keyword Args:
        exact (Callable, optional): the divergence of the exact engine;
            ``None`` (the default) for the incremental ones.
        compile (bool): use :class:`CompiledEngine`. Defaults to ``False``.
        split (str): how the exact engine cuts each window into former and
            current (:func:`~torchrl_maxconddiv.window.split_bounds`);
            anything but ``"halves"`` (the default) needs ``exact``.

    Examples:
        >>> windows = Windows(2, 1.0, 1.0)  # tau = 2
        >>> engine = windows.prepare(torch.Size([3]), 5, "cpu")  # d = 2 + 1 + 2
        >>> type(engine).__name__, windows.state.batch_size
        ('KernelEngine', torch.Size([3]))
        >>> s, a = torch.randn(3, 2), torch.randn(3, 1)
        >>> ended = torch.tensor([False, True, False])
        >>> reward = engine.step(s, a, s + 1, ended, None)
        >>> windows.state["length"].tolist()  # the 2nd env's episode ended
        [1, 0, 1]
    """

    #: (a class default too: a Windows pickled before splits existed loads)
    split: str = "halves"

    def __init__(
        self,
        tau: int,
        sigma: float,
        sigma_y: float,
        *,
        exact: Callable | None = None,
        compile: bool = False,
        split: Split = "halves",
    ) -> None:
        check_split(split)
        self.tau, self.sigma, self.sigma_y = tau, sigma, sigma_y
        self.exact, self.compile, self.split = exact, compile, split
        self.state: TensorDict | None = None
        self.engine: Engine | None = None

    @property
    def entries(self) -> tuple[str, ...]:
        return EXACT_ENTRIES if self.exact is not None else INCREMENTAL_ENTRIES

    def prepare(self, batch_shape: torch.Size, dim: int, device) -> Engine:
        """The engine for a step of ``batch_shape`` envs with transitions of
        size ``dim``, creating the state on first use (or after a change of
        shape while every window is empty)."""
        engine = self.engine
        if engine is not None and self._shape == (batch_shape, dim):
            return engine
        state = self.state
        width = 2 * self.tau
        if state is None or state.get("window").shape != (*batch_shape, dim, width):
            if state is not None and state.get("length").any():
                raise RuntimeError(
                    "MaxCondDivTransform holds windows shaped "
                    f"{tuple(state.get('window').shape)} but this step needs "
                    f"{(*batch_shape, dim, width)}: one instance serves one env "
                    "of a fixed batch size and observation size. Build one "
                    "transform per env, or call reset_window() first."
                )
            engine_type = ExactEngine if self.exact is not None else Engine
            self.state = state = engine_type.new_state(batch_shape, dim, width, device)
        n = batch_shape.numel()
        flat = state if state.batch_dims == 1 else state.reshape(n)
        self.engine = choose_engine(
            flat,
            self.tau,
            self.sigma,
            self.sigma_y,
            exact=self.exact,
            compile=self.compile,
            split=self.split,
        )
        self._shape = (batch_shape, dim)
        return self.engine

    def reset(self, mask: Tensor) -> None:
        """Empties the windows where ``mask`` (``[*batch]`` bool) is True."""
        if self.state is not None:
            self.state.select("length")[mask.to(self.state.device)] = 0

    def forget(self) -> None:
        """Drops the state and its shape."""
        self.state, self.engine = None, None

    def replace(self, state: TensorDict | None) -> None:
        """Takes ``state`` (e.g. loaded, or moved) as the state; the engine
        is chosen again at the next step."""
        self.state, self.engine = state, None

    def copy(self) -> Windows:
        """A copy with its own state (the engine is chosen again)."""
        other = Windows(
            self.tau,
            self.sigma,
            self.sigma_y,
            exact=self.exact,
            compile=self.compile,
            split=self.split,
        )
        other.state = None if self.state is None else self.state.clone()
        return other

    def __getstate__(self):
        # the engine holds views of the state: a copy chooses its own
        state = self.__dict__.copy()
        state["engine"] = None
        return state
