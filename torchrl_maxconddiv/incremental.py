r"""O(tau d) per-step CCSD of a sliding window, by updating kernel row sums.

The estimator (:func:`torchrl_maxconddiv.ccsd`) needs, for every transition
``j`` of the window, four row sums over the former (F) and current (C) halves:

.. math::

    A^F_j = \sum_{i \in F} K_{ji}, \quad A^C_j = \sum_{i \in C} K_{ji}, \quad
    B^F_j = \sum_{i \in F} K_{ji} L_{ji}, \quad B^C_j = \sum_{i \in C} K_{ji} L_{ji},

from which

.. math::

    \log S_f = \operatorname{lse}_{j \in F}(\log B^F_j - 2 \log A^F_j), \quad
    \log X_{fc} = \operatorname{lse}_{j \in F}(\log B^C_j - \log A^F_j - \log A^C_j),

and symmetrically over C. When the window slides by one transition, one
transition ``o`` leaves F, the oldest of C (``m``) moves to F and the new one
(``p``) enters C: each row sum changes by at most three terms, the kernels
between every row and ``o``, ``m``, ``p`` (three kernel rows, O(2 tau d)). ``K L`` is
one Gaussian kernel on ``z = (x / sigma, y / sigma_y)``, so the three rows give
both ``K`` and ``K L``. The rows are one batched matrix product with cached
squared norms, on windows centred on their episode's first transition (float64:
the expansion ``|u|^2 + |v|^2 - 2 u.v`` then loses about ``1e-16 R^2 / sigma^2``
in a log-kernel, for points within ``R`` of that anchor).

**Stability.** Each sum is held as ``m * exp(c)`` (a streaming logsumexp): adding a
term ``exp(l)`` raises ``c`` to ``max(c, l)``, so ``m <= 2 tau`` and nothing
underflows, even when every cross-kernel entry is below ``exp(-1250)``.
Removing a term subtracts ``exp(l - c) <= 1`` from ``m``; when ``m`` falls below
``refresh_below`` (cancellation) that row's four sums are recomputed exactly
(O(2 tau d) for the row). Rows live at most ``2 tau`` steps, so rounding errors
cannot accumulate beyond ``~6 tau`` operations per sum, whatever the run length.

All functions are pure: they take and return tensors (the state is a
:class:`SlidingState`, a tuple of tensors with a leading env dimension ``N``).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from torchrl_maxconddiv._cpu_kernel import KernelStepper, kernel_applies
from torchrl_maxconddiv.functional import EXP_MIN, logsumexp
from torchrl_maxconddiv.window import ring_view

__all__ = [
    "KernelStepper",
    "SlidingState",
    "end_episodes",
    "init_state",
    "step",
    "window_view",
]

_A_F, _A_C, _B_F, _B_C = range(4)


class SlidingState(NamedTuple):
    """Ring-buffer windows and row sums of ``N`` envs.

    Attributes:
        window: ``[N, d, W]`` transitions ``concat(s_t, a_t, s_{t+1})`` minus
            ``anchor``, one column per ring slot (coordinate-major, so that a
            kernel row is a sweep over contiguous memory).
        anchor: ``[N, d]`` the first transition of each env's current episode.
        sqnorm: ``[N, 2, W]`` squared norms of each slot's x part and y part.
        start: ``[N]`` slot of the oldest transition.
        length: ``[N]`` number of transitions held (``<= W``).
        mant: ``[N, 4, W]`` mantissas of the row sums ``A^F, A^C, B^F, B^C``.
        scale: ``[N, 4, W]`` their log scales (sum = ``mant * exp(scale)``).
        err: ``[N, 4, W]`` a running bound on the rounding error of ``mant``.
    """

    window: Tensor
    anchor: Tensor
    sqnorm: Tensor
    start: Tensor
    length: Tensor
    mant: Tensor
    scale: Tensor
    err: Tensor


def init_state(
    n_envs: int,
    width: int,
    dim: int,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> SlidingState:
    """Empty windows of ``width`` transitions of size ``dim`` for ``n_envs`` envs.

    Args:
        n_envs (int): the number of envs ``N``.
        width (int): the window length ``W = 2 tau``.
        dim (int): the transition size ``d``.

    Keyword Args:
        dtype (torch.dtype, optional): of the sums and windows. Defaults to
            ``torch.float64``.
        device (torch.device or str, optional): Defaults to ``None`` (torch's
            default device).

    Examples:
        >>> state = init_state(2, 8, 5)
        >>> state.window.shape, state.length.tolist()
        (torch.Size([2, 5, 8]), [0, 0])
    """
    return SlidingState(
        window=torch.zeros(n_envs, dim, width, dtype=dtype, device=device),
        anchor=torch.zeros(n_envs, dim, dtype=dtype, device=device),
        sqnorm=torch.zeros(n_envs, 2, width, dtype=dtype, device=device),
        start=torch.zeros(n_envs, dtype=torch.long, device=device),
        length=torch.zeros(n_envs, dtype=torch.long, device=device),
        mant=torch.zeros(n_envs, 4, width, dtype=dtype, device=device),
        scale=torch.full((n_envs, 4, width), _floor(dtype), dtype=dtype, device=device),
        err=torch.zeros(n_envs, 4, width, dtype=dtype, device=device),
    )


def window_view(state: SlidingState) -> tuple[Tensor, Tensor]:
    """The windows oldest-first, ``[N, W, d]``, and their lengths (left-aligned)."""
    return ring_view(state.window, state.anchor, state.start, state.length)


def end_episodes(
    state: SlidingState, done: Tensor, *, inplace: bool = False
) -> SlidingState:
    """Empties the windows of the envs flagged in ``done`` (``[N]`` bool)."""
    if inplace:
        state.length.masked_fill_(done, 0)
        return state
    return state._replace(
        length=torch.where(done, torch.zeros_like(state.length), state.length)
    )


def _floor(dtype: torch.dtype) -> float:
    # The same floor as log_gaussian_kernel: exp of it is 0, and it never overflows.
    return torch.finfo(dtype).min / 64  # (the CPU kernel's FLOOR for float64)


def _part_norms(v: Tensor, x_dim: int) -> Tensor:
    """Squared norms of the x and y parts: ``[..., d] -> [..., 2]``."""
    sq = v.square()
    return torch.stack([sq[..., :x_dim].sum(-1), sq[..., x_dim:].sum(-1)], -1)


def _log_kernels(
    window: Tensor,
    sqnorm: Tensor,
    queries: Tensor,
    query_norms: Tensor,
    x_dim: int,
    sigma: float,
    sigma_y: float,
) -> tuple[Tensor, Tensor]:
    """log K and log(K L), ``[N, q, W]``, between ``q`` queries and every slot.

    ``queries`` ``[N, q, d]`` are centred like the window; ``query_norms`` is
    ``[N, q, 2]``.
    """
    n_q = queries.shape[1]
    is_x = torch.arange(queries.shape[-1], device=queries.device) < x_dim
    split = torch.cat([queries * is_x, queries * ~is_x], 1)  # [N, 2q, d]
    dots = torch.bmm(split, window)  # [N, 2q, W]: x parts, then y parts
    norms = query_norms.transpose(1, 2).reshape(-1, 2 * n_q, 1)
    sq = (norms + sqnorm.repeat_interleave(n_q, 1) - 2 * dots).clamp_min(0.0)
    log_k = sq[:, :n_q].mul(-0.5 / sigma**2)
    log_kl = log_k - sq[:, n_q:].mul(0.5 / sigma_y**2)
    floor = _floor(window.dtype)
    return log_k.clamp_min(floor), log_kl.clamp_min(floor)


def _exp(values: Tensor) -> Tensor:
    return torch.exp(values.clamp_min(EXP_MIN))  # see functional.EXP_MIN


def _masked_lse(values: Tensor, mask: Tensor) -> Tensor:
    return logsumexp(values, -1, mask)


def _membership(start: Tensor, length: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """Former and current masks ``[N, W]`` over ring slots."""
    age = (torch.arange(width, device=start.device)[None, :] - start[:, None]) % width
    n_former = (length // 2)[:, None]
    former = age < n_former
    current = (age >= n_former) & (age < length[:, None])
    return former, current


def _exact_sums(
    log_k: Tensor, log_kl: Tensor, former: Tensor, current: Tensor
) -> tuple[Tensor, Tensor]:
    """(mant, scale) ``[..., 4]`` of a row's four sums, from its kernel row."""
    rows = torch.stack([log_k, log_k, log_kl, log_kl], -2)  # [..., 4, W]
    members = torch.stack([former, current, former, current], -2)
    logs = _masked_lse(rows, members)
    empty = torch.isneginf(logs)
    return (
        (~empty).to(logs.dtype),
        torch.where(empty, torch.full_like(logs, _floor(logs.dtype)), logs),
    )


def step(
    state: SlidingState,
    z: Tensor,
    x_dim: int,
    sigma: float,
    sigma_y: float,
    *,
    step_mask: Tensor | None = None,
    rtol: float = 1e-9,
    inplace: bool = False,
    backend: str = "auto",
) -> tuple[SlidingState, Tensor]:
    """Append ``z`` (``[N, d]``) to every window and return the new CCSD of each.

    Same semantics as the exact transform path: the oldest transition is dropped
    beyond ``W``; the reward is 0 while a window holds fewer than 2 transitions.
    Envs outside ``step_mask`` are left untouched and get 0. Empty the windows
    of ended episodes afterwards with :func:`end_episodes`.

    Args:
        state (SlidingState): the windows of ``N`` envs (:func:`init_state`).
        z (Tensor): ``[N, d]``, the new transitions ``concat(s_t, a_t, s_{t+1})``.
        x_dim (int): the size of ``x = concat(s_t, a_t)``.
        sigma (float): Gaussian kernel width on ``x``.
        sigma_y (float): Gaussian kernel width on ``y = s_{t+1}``.

    Keyword Args:
        step_mask (Tensor, optional): ``[N]`` bool, the envs that step.
            Defaults to ``None`` (all of them).
        rtol (float, optional): a row's sums are recomputed exactly once the
            running bound on their rounding error exceeds ``rtol`` times their
            value (cancellation when dominant terms leave); ``inf`` disables it
            (for tests). Defaults to ``1e-9``.
        inplace (bool, optional): update the state's tensors in place where
            the backend can (saves copies per step) instead of returning new
            ones; the torch backend still returns some fields as new tensors,
            so use the returned state (or copy it into the held tensors, as
            :class:`~torchrl_maxconddiv.engine.TorchEngine` does). Defaults
            to ``False``.
        backend (str, optional): ``"torch"`` (tensor ops, any device,
            traceable by :func:`torch.compile`), ``"cpu_kernel"`` (one compiled
            loop, :mod:`torchrl_maxconddiv._cpu_kernel`; float64 CPU states
            only) or ``"auto"``: the kernel where it applies, else torch. Both
            give the same rewards and states (within rounding) and continue
            each other's windows. Defaults to ``"auto"``.

    Returns:
        ``(new_state, reward)``, reward ``[N]`` in the state's dtype.

    Examples:
        >>> import torch
        >>> from torchrl_maxconddiv import ccsd
        >>> from torchrl_maxconddiv import incremental as inc
        >>> z = torch.randn(6, 5, dtype=torch.float64)  # 6 steps, d = 3 + 2
        >>> state = inc.init_state(1, 6, 5)
        >>> for t in range(6):
        ...     state, reward = inc.step(state, z[t : t + 1], 3, 1.0, 1.0)
        >>> exact = ccsd(z[:3, :3], z[:3, 3:], z[3:, :3], z[3:, 3:])
        >>> torch.allclose(reward[0], exact)
        True
    """
    if backend not in ("auto", "torch", "cpu_kernel"):
        raise ValueError(
            f"backend must be 'auto', 'torch' or 'cpu_kernel', got {backend!r}."
        )
    kernel = backend == "cpu_kernel" or (backend == "auto" and _kernel_applies(state))
    if kernel and not torch.compiler.is_compiling():
        return _kernel_step(state, z, x_dim, sigma, sigma_y, step_mask, rtol, inplace)
    window, anchor, sqnorm, start, length, mant, scale, err = state
    eps = torch.finfo(window.dtype).eps
    n_envs, dim, width = window.shape
    z = z.to(window.dtype)
    if step_mask is None:
        active = torch.ones(n_envs, dtype=torch.bool, device=window.device)
    else:
        active = step_mask

    # Who leaves (o), who moves from C to F (m), where the new one goes (p).
    full = active & (length == width)
    length_1 = length - full.long()
    start_1 = (start + full.long()) % width
    n_former = length // 2 - full.long()  # former count once o has left
    move = active & ((length_1 + 1) // 2 > n_former)  # F grows by one
    slot_m = (start_1 + n_former) % width  # oldest of the current half
    slot_p = (start_1 + length_1) % width
    anchor = torch.where((active & (length_1 == 0))[:, None], z, anchor)
    z_c = z - anchor
    z_norms = _part_norms(z_c, x_dim)  # [N, 2]

    old = torch.stack([start, slot_m], 1)  # [N, 2]
    queries = torch.cat(
        [window.gather(2, old[:, None].expand(-1, dim, -1)).mT, z_c[:, None]], 1
    )
    query_norms = torch.cat(
        [sqnorm.gather(2, old[:, None].expand(-1, 2, -1)).mT, z_norms[:, None]], 1
    )
    log_k, log_kl = _log_kernels(
        window, sqnorm, queries, query_norms, x_dim, sigma, sigma_y
    )
    slots = torch.arange(width, device=window.device)
    self_p = slots == slot_p[:, None]  # [N, W]
    log_k_p = log_k[:, 2].masked_fill(self_p, 0.0)
    log_kl_p = log_kl[:, 2].masked_fill(self_p, 0.0)

    # Per component (A^F, A^C, B^F, B^C): o leaves F (full windows), m moves
    # from C to F, p enters C. All subtractions first, then all additions.
    sub_log = torch.stack([log_k[:, 0], log_k[:, 1], log_kl[:, 0], log_kl[:, 1]], 1)
    sub_on = torch.stack([full, move, full, move], 1)[:, :, None]
    add_log = torch.stack([log_k[:, 1], log_k_p, log_kl[:, 1], log_kl_p], 1)
    add_on = torch.stack([move, active, move, active], 1)[:, :, None]
    # Error bound: each kernel term carries the expansion's error (relative
    # ~eps |u|^2 / sigma^2 within the anchored window), each result its rounding.
    zero = mant.new_zeros(())
    eps_t = (
        4 * eps * (1.0 + sqnorm.amax(-1) @ sqnorm.new_tensor([sigma**-2, sigma_y**-2]))
    )[:, None, None]
    term = torch.where(sub_on, _exp(sub_log - scale), zero)
    mant = mant - term
    err = err + eps_t * term + eps * mant.abs()
    new_scale = torch.where(add_on, torch.maximum(scale, add_log), scale)
    rescale = _exp(scale - new_scale)
    term = torch.where(add_on, _exp(add_log - new_scale), zero)
    mant = mant * rescale + term
    err = err * rescale + eps_t * term + eps * mant
    scale = new_scale

    # Rows p and m: their four sums exactly, from their kernel rows (m's
    # self-term just moved from C to F, which would cancel most of its C sums).
    # m's row still sees the old content of slot p: put K(m, p) there.
    length_2 = length_1 + active.long()
    former, current = _membership(start_1, length_2, width)
    valid = former | current
    self_m = slots == slot_m[:, None]
    k_mp = log_k_p.gather(1, slot_m[:, None])
    kl_mp = log_kl_p.gather(1, slot_m[:, None])
    log_k_m = torch.where(self_p, k_mp, log_k[:, 1]).masked_fill(self_m, 0.0)
    log_kl_m = torch.where(self_p, kl_mp, log_kl[:, 1]).masked_fill(self_m, 0.0)
    m_pm, s_pm = _exact_sums(
        torch.stack([log_k_p, log_k_m], 1),
        torch.stack([log_kl_p, log_kl_m], 1),
        former[:, None],
        current[:, None],
    )  # [N, 2, 4]
    at_p = (self_p & active[:, None])[:, None, :]
    at_m = (self_m & move[:, None])[:, None, :]
    mant = torch.where(at_p, m_pm[:, 0, :, None], mant)
    scale = torch.where(at_p, s_pm[:, 0, :, None], scale)
    mant = torch.where(at_m, m_pm[:, 1, :, None], mant)
    scale = torch.where(at_m, s_pm[:, 1, :, None], scale)
    err = torch.where(at_p | at_m, 8 * eps * mant, err)
    if not inplace:
        window, sqnorm = window.clone(), sqnorm.clone()
    row_p = slot_p[:, None, None]
    kept = window.gather(2, row_p.expand(-1, dim, 1))[..., 0]
    window.scatter_(
        2, row_p.expand(-1, dim, 1), torch.where(active[:, None], z_c, kept)[..., None]
    )
    kept = sqnorm.gather(2, row_p.expand(-1, 2, 1))[..., 0]
    sqnorm.scatter_(
        2,
        row_p.expand(-1, 2, 1),
        torch.where(active[:, None], z_norms, kept)[..., None],
    )

    # Rows whose sums lost precision to cancellation are recomputed exactly;
    # rows outside the window are cleared.
    mant = torch.where(valid[:, None, :], mant, zero)
    scale = torch.where(valid[:, None, :], scale, _floor(scale.dtype))
    has_f, has_c = former.any(-1), current.any(-1)  # [N]: non-empty halves
    need = torch.stack([has_f, has_c, has_f, has_c], 1)[:, :, None] & valid[:, None]
    stale = ((err > rtol * mant) & need).any(1)  # [N, W]
    n_stale = int(stale.sum(-1).max())
    if n_stale:
        # Up to n_stale rows per env, as queries of one batched kernel product
        # (envs with fewer repeat a row: recomputing it twice is harmless).
        rows = torch.sort(stale.long(), dim=-1, descending=True, stable=True).indices
        rows = rows[:, :n_stale]  # stale rows first, then valid ones
        queries = window.gather(2, rows[:, None].expand(-1, dim, -1)).mT
        q_norms = sqnorm.gather(2, rows[:, None].expand(-1, 2, -1)).mT
        rk, rkl = _log_kernels(window, sqnorm, queries, q_norms, x_dim, sigma, sigma_y)
        self_r = slots == rows[..., None]  # [N, R, W]
        m_r, s_r = _exact_sums(
            rk.masked_fill(self_r, 0.0),
            rkl.masked_fill(self_r, 0.0),
            former[:, None],
            current[:, None],
        )  # [N, R, 4]
        index = rows[:, None].expand(-1, 4, -1)
        mant = mant.scatter(2, index, m_r.mT)
        scale = scale.scatter(2, index, s_r.mT)
        err = err.scatter(2, index, 8 * eps * m_r.mT)

    # The divergence of each window.
    log_sum = torch.log(mant.clamp_min(torch.finfo(mant.dtype).tiny)) + scale
    a_f, a_c, b_f, b_c = log_sum.unbind(1)
    terms = torch.stack(
        [b_f - a_f - a_f, b_c - a_f - a_c, b_c - a_c - a_c, b_f - a_c - a_f], 1
    )
    members = torch.stack([former, former, current, current], 1)
    log_s_f, log_x_fc, log_s_c, log_x_cf = _masked_lse(terms, members).unbind(1)
    reward = (log_s_f - log_x_fc) + (log_s_c - log_x_cf)
    reward = torch.where(active & (length_2 >= 2), reward, torch.zeros_like(reward))
    mant_state = (mant, scale, torch.where(valid[:, None, :], err, zero))
    new_state = SlidingState(window, anchor, sqnorm, start_1, length_2, *mant_state)
    return new_state, reward


def _kernel_applies(state: SlidingState) -> bool:
    return kernel_applies(state)


def _kernel_step(state, z, x_dim, sigma, sigma_y, step_mask, rtol, inplace):
    if not inplace:
        state = SlidingState(*(t.clone() for t in state))
    return state, KernelStepper(state)(z, x_dim, sigma, sigma_y, step_mask, rtol)
