r"""TorchRL transforms: the MaxCondDiv intrinsic reward, the paper's rounding noise.

:class:`MaxCondDivTransform` writes the reward at each env step;
:class:`MaxCondDivPostProc` writes the same reward on collected batches. Both
read and write keys on the reward contract of
:class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform` and leave the
arithmetic to an engine of :mod:`torchrl_maxconddiv.engine`.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from numbers import Real
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform, UnaryTransform

from torchrl_maxconddiv._compat import get_entry
from torchrl_maxconddiv.batched import Carry, trajectory_ccsd
from torchrl_maxconddiv.engine import Windows
from torchrl_maxconddiv.estimators import cmmd, conditional_kl
from torchrl_maxconddiv.functional import ccsd, joint_csd
from torchrl_maxconddiv.intrinsic import IntrinsicRewardTransform, all_finite
from torchrl_maxconddiv.window import Split, check_split

__all__ = [
    "MaxCondDivPostProc",
    "MaxCondDivTransform",
    "RoundTransform",
    "SplitPosition",
]

_DIVERGENCES = ("conditional", "joint", "kl", "cmmd")

# state_dict names of the window state's entries (the names of the buffers that
# held them before the state was one TensorDict: older checkpoints still load)
_SAVED_AS = {
    "window": "_window",
    "anchor": "_window_anchor",
    "sqnorm": "_window_sqnorm",
    "start": "_window_start",
    "length": "_window_len",
    "mant": "_row_mant",
    "scale": "_row_scale",
    "err": "_row_err",
}
_CARRY_SAVED_AS = {"history": "_carry_history", "length": "_carry_len"}


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ValueError(f"{name} must be a real number > 0, got {value!r}.")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}.")
    return float(value)


def _windowed_kl(x_former, y_former, x_current, y_current, *, k: int) -> Tensor:
    """:func:`~torchrl_maxconddiv.estimators.conditional_kl`, 0 for windows whose
    halves are too small for the ``k``-th neighbour."""
    if x_former.shape[-2] < k or x_current.shape[-2] < k + 1:
        return x_former.new_zeros(x_former.shape[:-2])
    return conditional_kl(x_former, y_former, x_current, y_current, k=k)


def _save_td(td: TensorDictBase | None, names: dict, destination, prefix: str):
    if td is not None:
        for entry, value in td.items():
            destination[prefix + names[entry]] = value


def _load_td(
    state_dict, prefix: str, names: dict, entries, missing_keys: list
) -> TensorDict | None:
    """The TensorDict saved by :func:`_save_td` (``None`` if nothing, or only
    the empty tensors of a transform that had not stepped, was saved)."""
    found = {
        entry: state_dict[prefix + name]
        for entry, name in names.items()
        if prefix + name in state_dict
    }
    if not found or not all(v.numel() for v in found.values()):
        return None
    missing_keys.extend(prefix + names[e] for e in entries if e not in found)
    if "length" not in found:
        return None
    return TensorDict(
        {entry: found[entry].clone() for entry in entries if entry in found},
        batch_size=found["length"].shape,
        device=found["length"].device,
    )


def _move(td: TensorDictBase | None, fn) -> TensorDict | None:
    if td is None:
        return None
    moved = {key: fn(value) for key, value in td.items()}
    device = next(iter(moved.values())).device
    return TensorDict(moved, batch_size=td.batch_size, device=device)


class _WindowRewardTransform(IntrinsicRewardTransform):
    """What the env-side transform and the post-processor share: the window's
    arguments, the transitions read from a tensordict, the state's saving."""

    _name = "MaxCondDivTransform"
    #: the former/current split (a class default too, for older pickles)
    split: str = "halves"

    def __init__(
        self,
        tau: int,
        sigma: float,
        sigma_y: float | None,
        divergence: str,
        split: str = "halves",
        **contract,
    ) -> None:
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 1:
            raise ValueError(f"tau must be an integer >= 1, got {tau!r}.")
        sigma = _check_positive("sigma", sigma)
        sigma_y = sigma if sigma_y is None else _check_positive("sigma_y", sigma_y)
        if divergence not in _DIVERGENCES:
            raise ValueError(
                f"divergence must be one of {sorted(_DIVERGENCES)}, got {divergence!r}."
            )
        check_split(split)
        super().__init__(**contract)
        self.tau = tau
        self.sigma = sigma
        self.sigma_y = sigma_y
        self.divergence = divergence
        self.split = split

    # ---------------------------------------------------------------- inputs
    def _parts(self, tensordict, next_tensordict) -> tuple[Tensor, Tensor, Tensor]:
        """``(s_t, a_t, s_{t+1})``, each ``[*batch, .]``, as the tensordicts hold."""
        return (
            self._features(tensordict, "root"),
            self._action(tensordict),
            self._features(next_tensordict, "next"),
        )

    def _raise_nonfinite(self, s_t: Tensor, a_t: Tensor, s_next: Tensor):
        self._check_finite(
            **{
                f"action {self.action_key!r}": a_t,
                f"observation {self.observation_keys} at time t": s_t,
                f"observation {self.observation_keys} at time t+1": s_next,
            }
        )

    def _trajectory_inputs(self, tensordict, next_tensordict):
        """``z`` ``[N, T, d]`` (finite, the observations' dtype), ``x_dim`` and
        ``done`` ``[N, T]`` of a trajectory batch ``[..., T]``."""
        s_t, a_t, s_next = self._parts(tensordict, next_tensordict)
        a_t = a_t.to(s_t.dtype)
        z = torch.cat([s_t, a_t, s_next], -1)
        if not all_finite(z):
            self._raise_nonfinite(s_t, a_t, s_next)
        n = tensordict.batch_size[:-1].numel()
        t_len = tensordict.batch_size[-1]
        done = self._done(next_tensordict).reshape(n, t_len, -1).any(-1)
        return z.reshape(n, t_len, -1), s_t.shape[-1] + a_t.shape[-1], done

    def _mismatch(self, held: int, n_rows: int) -> RuntimeError:
        return RuntimeError(
            f"{self._name} carries windows for {held} envs but got a batch "
            f"of {n_rows}: feed batches of the same envs, or call reset_carry() "
            "first."
        )

    # ----------------------------------------------------------------- state
    @property
    def window_state(self) -> TensorDict | None:
        """The per-env window state, a TensorDict shaped like the env batch.

        ``None`` before the first step. Its entries are described in
        :class:`~torchrl_maxconddiv.engine.Windows`.
        """
        return self._windows.state

    def clone(self):
        other = super().clone()
        other._windows = self._windows.copy()
        return other

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse=recurse)
        self._windows.replace(_move(self._windows.state, fn))
        return self

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        _save_td(self._windows.state, _SAVED_AS, destination, prefix)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors
    ):
        ours = {prefix + name for name in self._saved_names()}
        self._load_own(state_dict, prefix, missing)
        rest = {k: v for k, v in state_dict.items() if k not in ours}
        super()._load_from_state_dict(
            rest, prefix, local_metadata, strict, missing, unexpected, errors
        )

    def _saved_names(self) -> list[str]:
        return list(_SAVED_AS.values())

    def _load_own(self, state_dict, prefix, missing) -> None:
        self._windows.replace(
            _load_td(state_dict, prefix, _SAVED_AS, self._windows.entries, missing)
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(tau={self.tau}, sigma={self.sigma}, "
            f"sigma_y={self.sigma_y}, observation_keys={self.observation_keys}, "
            f"action_key={self.action_key!r}, out_key={self.out_key!r}, "
            f"divergence={self.divergence!r}, split={self.split!r})"
        )


class MaxCondDivTransform(_WindowRewardTransform):
    r"""Writes the MaxCondDiv intrinsic reward (conditional CS divergence) at each step.

    For each env of the batch the transform keeps the current episode's last
    ``2 * tau`` transitions :math:`(s_t, a_t, s_{t+1})`. At every step it

    1. appends the new transition (dropping the oldest one beyond ``2 * tau``);
    2. writes to ``("next", out_key)`` the divergence between the window's
       *former* part and its *current* part (``split``: by default its oldest
       :math:`\lfloor n/2 \rfloor` transitions and the rest), or 0 while the
       window holds fewer than two transitions; with the default
       ``divergence`` this is
       :func:`~torchrl_maxconddiv.ccsd` with :math:`x = (s_t, a_t)` and
       :math:`y = s_{t+1}` (natural log, Gaussian kernels of width ``sigma``):

       .. math::

           r_t = \log \frac{S_f}{X_{fc}} + \log \frac{S_c}{X_{cf}};

    3. empties the window of every env whose episode ended (``done``) at this
       step. A reset empties the windows it resets and leaves the others alone.

    Reference: "Maximum Conditional Divergence" exploration (MaxCondDiv),
    Section 3 and Proposition 2.

    The windows are state *owned by the transform*, one
    :class:`~tensordict.TensorDict` shaped like the env batch
    (:attr:`window_state`, created at the first step), not carried in the
    rollout: nothing window-sized is written into a rollout or a collected
    batch, and :meth:`state_dict` saves it. One instance serves one env (of any
    batch size); inside a :class:`~torchrl.envs.ParallelEnv`, each worker has
    its own copy.

    The keys follow the reward contract of
    :class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`: the
    transform reads ``observation_keys`` and ``action_key`` at time ``t``,
    ``observation_keys`` and ``done_key`` under ``"next"``, and writes one new
    reward key, ``("next", out_key)``, as TorchRL's ``RNDTransform`` writes its
    own; mixing it into ``reward_key`` is opt-in (``replace_reward``,
    ``beta``).

    Args:
        tau (int): half the window length: ``2 * tau`` transitions are kept,
            ``>= 1``.
        sigma (float, optional): Gaussian kernel width on :math:`x` (and
            :math:`y`), ``> 0``. Defaults to ``1.0``.

    Keyword Args:
        sigma_y (float, optional): kernel width on :math:`y = s_{t+1}`.
            Defaults to ``sigma``.
        observation_keys (NestedKey or sequence of NestedKey, optional): the
            state :math:`s`; several keys are flattened and concatenated in the
            given order. Must hold floating tensors. Defaults to
            ``"observation"``.
        action_key (NestedKey, optional): the action :math:`a_t`, cast to the
            observations' dtype and flattened (one-hot actions stay one-hot).
            Defaults to ``"action"``.
        out_key (NestedKey, optional): where the intrinsic reward goes, under
            ``"next"``. Defaults to ``"intrinsic_reward"``.
        reward_key (NestedKey, optional): the env's reward. Defaults to
            ``"reward"``.
        replace_reward (bool, optional): also write the intrinsic reward into
            ``reward_key`` (reward-free training), keeping the env's reward
            under ``extrinsic_reward_key``. Defaults to ``False``.
        beta (float, optional): write :math:`r_E + \beta r_I` (the paper's
            eq. 8) into ``reward_key``, keeping the env's reward under
            ``extrinsic_reward_key``. Exclusive with ``replace_reward``.
            Defaults to ``None`` (no mixing).
        extrinsic_reward_key (NestedKey, optional): see ``replace_reward`` and
            ``beta``. Defaults to ``"extrinsic_reward"``.
        done_key (NestedKey, optional): the end-of-episode flag. Defaults to
            ``"done"``.
        reset_key (NestedKey, optional): the reset key. Defaults to ``None``:
            inferred from the parent env; an env with several reset keys (e.g.
            one per agent group) needs it set, a reset after the first step
            raises a :class:`RuntimeError` otherwise.
        divergence (str, optional): ``"conditional"`` (MaxCondDiv),
            ``"joint"`` (the MaxJDiv ablation,
            :func:`~torchrl_maxconddiv.joint_csd`), ``"kl"`` (the k-NN
            conditional KL, :func:`~torchrl_maxconddiv.estimators.conditional_kl`,
            0 on windows too small for the ``k``-th neighbour) or ``"cmmd"``
            (:func:`~torchrl_maxconddiv.estimators.cmmd`). Defaults to
            ``"conditional"``.
        split (str, optional): how a window of ``n`` transitions is cut
            (:func:`~torchrl_maxconddiv.window.split_bounds`):
            ``"halves"``: former = the oldest :math:`\lfloor n/2 \rfloor`,
            current = the rest (Proposition 2); ``"overlap"``: former = the
            oldest ``n - 1``, current = all ``n`` (the paper's Fig. 1 caption,
            "consistent with Storck et al."); ``"newest"``: former = the oldest
            ``n - 1``, current = the newest transition alone. The k-NN
            ``divergence="kl"`` needs ``"halves"`` (its neighbour distances
            are 0 between overlapping parts, and a one-sample current part has
            no neighbour). Defaults to ``"halves"``.
        method (str, optional): ``"incremental"``: O(tau d) per env and step by
            updating kernel row sums (:mod:`torchrl_maxconddiv.incremental`),
            equal to the exact estimator up to rounding, conditional divergence
            and ``split="halves"`` (any device), ``"newest"`` or ``"overlap"``
            (the CPU kernel: a float64 state on the CPU) only; ``"exact"``:
            recompute the divergence on every window, O(tau^2 d). Defaults to
            ``None``: ``"incremental"`` for the conditional divergence,
            ``"exact"`` otherwise.
        compile (bool, optional): run the incremental step's torch ops through
            :func:`torch.compile` (for GPUs; on CPU the default compiled
            kernel is faster). Defaults to ``False``.
        k (int, optional): the neighbour rank of ``divergence="kl"``,
            ``1 <= k < tau``. Defaults to ``1``.
        lam (float, optional): the ridge :math:`\lambda` of
            ``divergence="cmmd"``, ``> 0``. Defaults to ``0.1``.

    A non-finite value in an observation or an action raises a
    :class:`ValueError` naming the key, before any state is changed. A
    non-finite reward from finite inputs raises a :class:`RuntimeError`,
    except for ``divergence="kl"``, whose k-NN estimate is infinite on
    repeated samples: that reward is written as 0, counted in
    :attr:`nonfinite_count` and warned about once.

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
        >>> env.transform.window_state["length"]
        tensor(5)
        >>> "window" in rollout.keys(True, True)  # the window stays with the transform
        False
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
        divergence: Literal["conditional", "joint", "kl", "cmmd"] = "conditional",
        split: Split = "halves",
        method: Literal["incremental", "exact"] | None = None,
        compile: bool = False,
        k: int = 1,
        lam: float = 0.1,
    ) -> None:
        super().__init__(
            tau,
            sigma,
            sigma_y,
            divergence,
            split,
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
        if method is None:
            method = "incremental" if divergence == "conditional" else "exact"
        if method not in ("incremental", "exact"):
            raise ValueError(
                f"method must be 'incremental' or 'exact', got {method!r}."
            )
        if method == "incremental" and divergence != "conditional":
            raise ValueError(
                "method='incremental' computes the conditional divergence only; "
                f"use method='exact' with divergence={divergence!r}."
            )
        if divergence == "kl" and split != "halves":
            raise ValueError(
                "divergence='kl' needs split='halves': the k-NN distances are 0 "
                "between overlapping parts and undefined for a one-sample "
                f"current part, got split={split!r}."
            )
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be an integer >= 1, got {k!r}.")
        if divergence == "kl" and k >= tau:
            raise ValueError(
                f"divergence='kl' needs k < tau (got k={k}, tau={tau}): a "
                "window of 2 tau must hold k former and k + 1 current samples."
            )
        self.method = method
        self.compile = bool(compile)
        self.k = k
        self.lam = _check_positive("lam", lam)
        exact = self._divergence_fn() if method == "exact" else None
        self._windows = Windows(
            tau,
            self.sigma,
            self.sigma_y,
            exact=exact,
            compile=self.compile,
            split=split,
        )
        self._nonfinite = 0
        self._warned = False

    def _divergence_fn(self):
        """The divergence of one batch of windows' halves, ``f(x_f, y_f, x_c, y_c)``."""
        widths = {"sigma": self.sigma, "sigma_y": self.sigma_y}
        if self.divergence == "conditional":
            return functools.partial(ccsd, **widths)
        if self.divergence == "joint":
            return functools.partial(joint_csd, **widths)
        if self.divergence == "kl":
            return functools.partial(_windowed_kl, k=self.k)
        return functools.partial(cmmd, **widths, lam=self.lam)

    @property
    def nonfinite_count(self) -> int:
        """How many non-finite ``divergence="kl"`` rewards were written as 0."""
        return self._nonfinite

    def reset_window(self) -> None:
        """Forgets every window, and its shape (e.g. before reuse on another env)."""
        self._windows.forget()

    # ----------------------------------------------------------------- hooks
    def _intrinsic_step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor | np.ndarray:
        batch_shape = next_tensordict.batch_size
        s_t, a_t, s_next = self._parts(tensordict, next_tensordict)
        dim = s_t.shape[-1] + a_t.shape[-1] + s_next.shape[-1]
        engine = self._windows.prepare(batch_shape, dim, s_t.device)
        if len(batch_shape) != 1:
            n = batch_shape.numel()
            s_t, a_t, s_next = (t.reshape(n, -1) for t in (s_t, a_t, s_next))
        reward = engine.step(
            s_t,
            a_t,
            s_next,
            self._done(next_tensordict),
            get_entry(tensordict, "_step"),
        )
        if reward is None:
            self._raise_nonfinite(s_t, a_t, s_next)
        return self._finite(reward)

    def _state_batch_shape(self) -> torch.Size | None:
        state = self._windows.state
        return None if state is None else state.batch_size

    def _reset_state(self, reset: Tensor) -> None:
        self._windows.reset(reset)

    def _intrinsic_trajectory(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        """Each row of a trajectory batch ``[..., T]`` from an empty window
        (emptied where ``done``), all steps at once for the conditional
        divergence with ``split="halves"`` (:mod:`torchrl_maxconddiv.batched`),
        step by step on the exact engine otherwise. The env-side state is
        not touched; to carry windows across consecutive collector batches use
        :class:`MaxCondDivPostProc`."""
        z, x_dim, done = self._trajectory_inputs(tensordict, next_tensordict)
        if self.divergence == "conditional" and self.split == "halves":
            reward, _ = trajectory_ccsd(
                z, done, x_dim, self.tau, self.sigma, self.sigma_y
            )
            return reward
        windows = Windows(
            self.tau,
            self.sigma,
            self.sigma_y,
            exact=self._divergence_fn(),
            split=self.split,
        )
        engine = windows.prepare(torch.Size([z.shape[0]]), z.shape[-1], z.device)
        return self._finite(engine.trajectory(z, x_dim, done))

    def _finite(self, reward: Tensor | np.ndarray) -> Tensor | np.ndarray:
        """``reward`` if finite (the kernel's arrays are checked already); the
        non-finite KL rewards as 0; a RuntimeError for any other divergence."""
        if isinstance(reward, np.ndarray) or all_finite(reward):
            return reward
        if self.divergence != "kl":
            raise RuntimeError(
                f"{self._name} computed a non-finite intrinsic reward from "
                "finite inputs; please report this with the window that produced it."
            )
        bad = ~torch.isfinite(reward)
        self._nonfinite += int(bad.sum())
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"{self._name}: the k-NN KL estimate of a window is not finite "
                "(repeated transitions); written as 0 and counted in "
                "nonfinite_count. Further ones are not warned about.",
                RuntimeWarning,
                stacklevel=2,
            )
        return torch.where(bad, torch.zeros_like(reward), reward)

    # ------------------------------------------------------- saving, loading
    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        destination[prefix + "nonfinite_count"] = torch.tensor(self._nonfinite)

    def _saved_names(self) -> list[str]:
        return [*super()._saved_names(), "nonfinite_count"]

    def _load_own(self, state_dict, prefix, missing) -> None:
        super()._load_own(state_dict, prefix, missing)
        count = state_dict.get(prefix + "nonfinite_count")
        self._nonfinite = 0 if count is None else int(count)


class MaxCondDivPostProc(_WindowRewardTransform):
    """MaxCondDiv rewards computed on collected batches instead of at each step.

    Give it to a collector as ``postproc``, with an env that does *not* carry a
    :class:`MaxCondDivTransform`: each batch ``[B, T]`` (``B`` envs, ``T``
    steps) gets, at every step, exactly the reward the env-side transform would
    have written. Each env's window is carried from one batch to the next, so
    consecutive batches of the same envs must come in order (``Collector``, or
    ``MultiSyncCollector`` with ``cat_results="stack"``). The carry is module
    state: :meth:`state_dict` saves it; :meth:`reset_carry` forgets it. The
    policy does not see the intrinsic reward during collection, which
    on-policy algorithms (PPO) do not need.

    It computes with the same engines as :class:`MaxCondDivTransform` (it holds
    a :class:`~torchrl_maxconddiv.engine.Windows`), and is not an env
    transform: inside an env it raises.

    Args:
        tau (int): half the window length, ``>= 1``.
        sigma (float, optional): Gaussian kernel width on :math:`x` (and
            :math:`y`), ``> 0``. Defaults to ``1.0``.

    Keyword Args:
        path (str, optional): ``"batched"`` (all steps at once,
            :mod:`torchrl_maxconddiv.batched`, carrying each env's last
            ``2 tau - 1`` transitions), ``"incremental"`` (the env-side
            transform's engine stepped over the batch's time dimension,
            carrying the window state; on CPU, the compiled kernel) or
            ``"auto"``: incremental on CPU, batched elsewhere. Both give the
            same rewards; each keeps its own carry. Defaults to ``"auto"``.
        sigma_y, observation_keys, action_key, out_key, reward_key,
            replace_reward, beta, extrinsic_reward_key, done_key, compile: as
            for :class:`MaxCondDivTransform`.
        divergence (str, optional): ``"conditional"`` only. Defaults to
            ``"conditional"``.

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

    _name = "MaxCondDivPostProc"

    def __init__(
        self,
        tau: int,
        sigma: float = 1.0,
        *,
        path: Literal["auto", "batched", "incremental"] = "auto",
        sigma_y: float | None = None,
        observation_keys: NestedKey | Sequence[NestedKey] = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey = "intrinsic_reward",
        reward_key: NestedKey = "reward",
        replace_reward: bool = False,
        beta: float | None = None,
        extrinsic_reward_key: NestedKey = "extrinsic_reward",
        done_key: NestedKey = "done",
        divergence: Literal["conditional"] = "conditional",
        compile: bool = False,
    ) -> None:
        if divergence != "conditional":
            raise ValueError("MaxCondDivPostProc supports divergence='conditional'.")
        if path not in ("auto", "batched", "incremental"):
            raise ValueError(
                f"path must be 'auto', 'batched' or 'incremental', got {path!r}."
            )
        super().__init__(
            tau,
            sigma,
            sigma_y,
            divergence,
            observation_keys=observation_keys,
            action_key=action_key,
            out_key=out_key,
            reward_key=reward_key,
            replace_reward=replace_reward,
            beta=beta,
            extrinsic_reward_key=extrinsic_reward_key,
            done_key=done_key,
        )
        self.path = path
        self.compile = bool(compile)
        self._windows = Windows(tau, self.sigma, self.sigma_y, compile=self.compile)
        self._carry: TensorDict | None = None

    def reset_carry(self) -> None:
        """Forgets the carried windows: the next batch starts every env afresh."""
        self._carry = None
        self._windows.forget()

    @property
    def carry_state(self) -> TensorDict | None:
        """The carry of ``path="batched"``, a TensorDict ``[B]``: each env's last
        ``2 tau - 1`` transitions ``"history"`` ``[2 tau - 1, d]`` (right-aligned)
        and how many are valid, ``"length"``. ``None`` before the first batch.
        (``path="incremental"`` carries :attr:`window_state` instead.)
        """
        return self._carry

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the rewards of a collected batch ``[B, T]`` (or ``[T]``).

        Each env continues the window carried from the previous batch (see
        ``path``); the carry is then updated to this batch's end.
        """
        return super().forward(tensordict)

    # ----------------------------------------------------------------- hooks
    def _intrinsic_step(self, tensordict, next_tensordict):
        raise RuntimeError(
            "MaxCondDivPostProc computes rewards on collected batches: give it to "
            "a collector as postproc; inside an env use MaxCondDivTransform."
        )

    def _state_batch_shape(self) -> torch.Size | None:
        return None  # no env-side state: resets do not reach it

    def _reset_state(self, reset: Tensor) -> None:
        pass  # never called: _state_batch_shape is None

    def _intrinsic_trajectory(self, tensordict, next_tensordict) -> Tensor:
        """The batch's rewards, each env continuing its carried window."""
        z, x_dim, done = self._trajectory_inputs(tensordict, next_tensordict)
        path = self.path
        if path == "auto":
            path = "incremental" if z.device.type == "cpu" else "batched"
        if path == "incremental":
            return self._stepped_rewards(z, done, x_dim)
        return self._batched_rewards(z, done, x_dim)

    def _stepped_rewards(self, z: Tensor, done: Tensor, x_dim: int) -> Tensor:
        n_rows = z.shape[0]
        held = self._windows.state
        if held is not None and held.batch_size != (n_rows,) and held["length"].any():
            raise self._mismatch(held.numel(), n_rows)
        engine = self._windows.prepare(torch.Size([n_rows]), z.shape[-1], z.device)
        return engine.trajectory(z, x_dim, done)

    def _batched_rewards(self, z: Tensor, done: Tensor, x_dim: int) -> Tensor:
        n_rows, dim = z.shape[0], z.shape[-1]
        carry, held = None, self._carry
        if held is not None and held.get("history").shape == (
            n_rows,
            2 * self.tau - 1,
            dim,
        ):
            carry = Carry(held.get("history"), held.get("length"))
        elif held is not None and held.get("length").any():
            raise self._mismatch(held.numel(), n_rows)
        reward, carry = trajectory_ccsd(
            z, done, x_dim, self.tau, self.sigma, self.sigma_y, carry=carry
        )
        self._carry = TensorDict(
            history=carry.history, length=carry.length, batch_size=[n_rows]
        )
        return reward

    # ------------------------------------------------------- saving, loading
    def clone(self):
        other = super().clone()
        other._carry = None if self._carry is None else self._carry.clone()
        return other

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse=recurse)
        self._carry = _move(self._carry, fn)
        return self

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        _save_td(self._carry, _CARRY_SAVED_AS, destination, prefix)

    def _saved_names(self) -> list[str]:
        return [*super()._saved_names(), *_CARRY_SAVED_AS.values()]

    def _load_own(self, state_dict, prefix, missing) -> None:
        super()._load_own(state_dict, prefix, missing)
        self._carry = _load_td(
            state_dict, prefix, _CARRY_SAVED_AS, tuple(_CARRY_SAVED_AS), missing
        )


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


def _last_dim_slice(spec: TensorSpec, index: slice, key: NestedKey) -> TensorSpec:
    """``spec`` restricted to ``index`` of its last dimension (a bounded or an
    unbounded box)."""
    if isinstance(spec, Bounded):
        return Bounded(
            low=spec.space.low[..., index].clone(),
            high=spec.space.high[..., index].clone(),
            dtype=spec.dtype,
            device=spec.device,
        )
    if isinstance(spec, Unbounded):
        width = len(range(spec.shape[-1])[index])
        return Unbounded(
            shape=(*spec.shape[:-1], width), dtype=spec.dtype, device=spec.device
        )
    raise TypeError(
        f"SplitPosition: the spec of {key!r} must be a Bounded or Unbounded box, "
        f"got {type(spec).__name__}."
    )


class SplitPosition(Transform):
    """Moves the first ``dims`` entries of the observation to a key of their own.

    The MuJoCo envs of :func:`~torchrl_maxconddiv.envs.make_env` keep the
    root's position in the observation (``obs[0]`` = x for Hopper and
    HalfCheetah, ``obs[:2]`` = x, y for Ant), which the evaluation grids count;
    the paper's observations leave it out (gymnasium's default). After this
    transform ``"observation"`` is the paper's (what the policy and the
    intrinsic reward read) and ``"position"`` holds the removed entries, so
    ``torch.cat([td["position"], td["observation"]], -1)`` is the full state
    again (the evaluation reads it so). Place it after the rounding and before
    the intrinsic reward.

    Args:
        dims (int): how many leading entries move (``>= 1``).

    Keyword Args:
        in_key (NestedKey): the observation. Default ``"observation"``.
        out_key (NestedKey): where the leading entries go. Default
            ``"position"``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), SplitPosition(1))
        >>> td = env.reset(seed=0)
        >>> td["position"].shape, td["observation"].shape
        (torch.Size([1]), torch.Size([2]))
    """

    def __init__(
        self,
        dims: int,
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "position",
    ) -> None:
        if isinstance(dims, bool) or not isinstance(dims, int) or dims < 1:
            raise ValueError(f"dims must be an integer >= 1, got {dims!r}.")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.dims = dims

    def _split(self, tensordict: TensorDictBase) -> TensorDictBase:
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        obs = tensordict.get(in_key, None)
        if obs is None:
            return tensordict
        if obs.shape[-1] <= self.dims:
            raise ValueError(
                f"SplitPosition: {in_key!r} has {obs.shape[-1]} entries, dims is "
                f"{self.dims}: nothing would be left."
            )
        tensordict.set(out_key, obs[..., : self.dims].clone())
        tensordict.set(in_key, obs[..., self.dims :].clone())
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._split(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._split(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._split(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        spec = observation_spec[in_key]
        if spec.shape[-1] <= self.dims:
            raise ValueError(
                f"SplitPosition: {in_key!r} has {spec.shape[-1]} entries, dims is "
                f"{self.dims}: nothing would be left."
            )
        observation_spec[out_key] = _last_dim_slice(
            spec, slice(None, self.dims), in_key
        )
        observation_spec[in_key] = _last_dim_slice(spec, slice(self.dims, None), in_key)
        return observation_spec
