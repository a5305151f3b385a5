r"""The incremental step of :mod:`torchrl_maxconddiv.incremental` as one CPU kernel.

Same state, same semantics and the same error control as
:func:`torchrl_maxconddiv.incremental.step`, written as loops that numba compiles:
the torch version is ~440 small tensor kernels per step, bound by dispatch
overhead on a CPU; this is one call whose cost is the arithmetic, O(2 tau d) per
env and step (three kernel rows, the update of every row's four sums, the
divergence).

Two differences in *how*, none in *what*:

- Squared distances are summed from coordinate differences (no norm expansion),
  on the same anchored window.
- A sum whose log scale is exactly ``0.0`` is held as a plain float (``mant`` is
  the sum): its terms ``exp(l)`` are then shared by the components that add or
  subtract the same kernel value, so a step costs six exponentials per row
  instead of eight with rescaling. Exact (re)computations put a sum on scale 0
  when it is at least ``exp(LINEAR_MIN)``, else on its log scale (the far-apart
  case: cross sums below ``exp(-1250)`` stay exact); a plain sum that shrinks
  below ``exp(LINEAR_MIN)`` moves to its log scale (one whose error bound grew
  is refreshed, as in the torch step).
  Both kinds of sum are valid states for the torch step as well: the two
  implementations can continue each other's windows.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange, uintp
from torch import Tensor

from torchrl_maxconddiv.functional import EXP_MIN

# A plain (scale 0) sum stays at or above exp(LINEAR_MIN): products of two such
# sums cannot underflow, and terms below exp(EXP_MIN) are negligible against it.
LINEAR_MIN = -600.0
_LINEAR_TINY = math.exp(LINEAR_MIN)
# Kernel values for plain sums are 0 below exp(PLAIN_EXP_MIN): against a sum
# >= exp(LINEAR_MIN), 2 tau such terms weigh < 2 tau e^-60 (far below one
# rounding), and their error-bound terms eps_t * e would be subnormal numbers,
# slow on x86. Sums on a log scale use the logs, not these values.
PLAIN_EXP_MIN = LINEAR_MIN - 60.0
_EPS = float(np.finfo(np.float64).eps)
_TINY = float(np.finfo(np.float64).tiny)
_HUGE = float(np.finfo(np.float64).max)
# an empty sum's log scale, as the torch step (incremental._floor(torch.float64))
FLOOR = float(np.finfo(np.float64).min) / 64

#: The kernel's code of each window split (``split_code`` of the entries).
#: ``"overlap"`` (former = the oldest n - 1, current = all n) keeps the state of
#: ``"newest"`` (former = the oldest n - 1, current = the newest alone): a sum
#: over the whole window is the former sum plus the newest's kernel value.
SPLIT_HALVES, SPLIT_NEWEST, SPLIT_OVERLAP = 0, 1, 2
SPLIT_CODES = {"halves": SPLIT_HALVES, "newest": SPLIT_NEWEST, "overlap": SPLIT_OVERLAP}

# Only the distance loops are re-associated (vectorised sums of squares).
_FAST = {"reassoc", "contract", "nsz"}


@njit(cache=True, error_model="numpy", inline="always")
def _exp(value):
    return math.exp(value) if value > EXP_MIN else 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _slot(first, age, width):
    """Ring slot of ``age`` in a window whose oldest is at ``first``, unsigned.

    (Unsigned indices spare numba's negative-index wraparound in hot loops.)
    """
    i = uintp(first) + uintp(age)
    return i - uintp(width) if i >= uintp(width) else i


@njit(cache=True, error_model="numpy", inline="always")
def _ranges(first, a_lo, a_hi, width):
    """The slots of ages ``a_lo..a_hi-1``: two unsigned ranges (the 2nd maybe empty)."""
    lo = _slot(first, a_lo, width)
    n = uintp(a_hi - a_lo)
    end = lo + n
    if end <= uintp(width):
        return ((lo, end), (uintp(0), uintp(0)))
    return ((lo, uintp(width)), (uintp(0), end - uintp(width)))


# exp(r) on |r| <= ln(2) / 2: Taylor to degree 12 (remainder < 2e-16 relative)
_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(12, -1, -1))
_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # fdlibm's split of ln 2: k * _LN2_HI is exact
_LN2_LO = 1.9082149292705877e-10
_ROUND = 1.5 * 2.0**52  # x + _ROUND rounds x to an integer, |x| < 2^51


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _vexp(x, out, bits, lo, hi):
    """``out[lo:hi] = exp(x[lo:hi])``, 0 at or below PLAIN_EXP_MIN; vectorised
    (1.5 ulp).

    Cody-Waite reduction ``x = k ln 2 + r`` and a polynomial in ``r``;
    ``2^k`` is built in the exponent bits of ``bits`` (int64 scratch). ``k``
    is rounded by adding :data:`_ROUND` (its low mantissa bits then hold
    ``k``), not by a float-to-int64 conversion, which AVX2 has no vector
    instruction for: LLVM would convert lane by lane (2.2x slower,
    ``results/benchmarks/vexp.json``).
    """
    scale = bits.view(np.float64)
    for i in range(uintp(lo), uintp(hi)):  # unsigned: no wraparound, vectorised
        v = max(x[i], EXP_MIN)
        t = v * _LOG2E + _ROUND  # no re-association here: t - _ROUND is k
        k = t - _ROUND
        r = (v - k * _LN2_HI) - k * _LN2_LO
        p = _TAYLOR[0]
        for c in _TAYLOR[1:]:
            p = p * r + c
        scale[i] = t
        out[i] = p
    for i in range(uintp(lo), uintp(hi)):  # the low bits of t are k + 2^51
        bits[i] = (bits[i] + 1023) << 52  # the high ones shift out
    for i in range(uintp(lo), uintp(hi)):
        out[i] = out[i] * scale[i] if x[i] > PLAIN_EXP_MIN else 0.0


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _sq4(window, queries, nq, k, row, lo, hi, out):
    """Adds coordinates ``k..k+3``' squared differences to ``out[row + 2 r]``
    for the first ``nq`` (1 or 3) queries."""
    a0, a1, a2, a3 = (
        queries[0, k],
        queries[0, k + 1],
        queries[0, k + 2],
        queries[0, k + 3],
    )
    if nq == 1:
        for j in range(lo, hi):
            t0, t1 = window[k, j] - a0, window[k + 1, j] - a1
            t2, t3 = window[k + 2, j] - a2, window[k + 3, j] - a3
            out[row, j] += (t0 * t0 + t1 * t1) + (t2 * t2 + t3 * t3)
        return
    b0, b1, b2, b3 = (
        queries[1, k],
        queries[1, k + 1],
        queries[1, k + 2],
        queries[1, k + 3],
    )
    c0, c1, c2, c3 = (
        queries[2, k],
        queries[2, k + 1],
        queries[2, k + 2],
        queries[2, k + 3],
    )
    for j in range(lo, hi):
        w0, w1 = window[k, j], window[k + 1, j]
        w2, w3 = window[k + 2, j], window[k + 3, j]
        t0, t1, t2, t3 = w0 - a0, w1 - a1, w2 - a2, w3 - a3
        out[row, j] += (t0 * t0 + t1 * t1) + (t2 * t2 + t3 * t3)
        t0, t1, t2, t3 = w0 - b0, w1 - b1, w2 - b2, w3 - b3
        out[row + uintp(2), j] += (t0 * t0 + t1 * t1) + (t2 * t2 + t3 * t3)
        t0, t1, t2, t3 = w0 - c0, w1 - c1, w2 - c2, w3 - c3
        out[row + uintp(4), j] += (t0 * t0 + t1 * t1) + (t2 * t2 + t3 * t3)


@njit(cache=True, error_model="numpy", fastmath=_FAST, inline="always")
def _sq1(window, queries, nq, k, row, lo, hi, out):
    """Adds coordinate ``k``'s squared differences to ``out[row + 2 r]`` for
    the first ``nq`` (1 or 3) queries."""
    q0 = queries[0, k]
    if nq == 1:
        for j in range(lo, hi):
            t0 = window[k, j] - q0
            out[row, j] += t0 * t0
        return
    q1, q2 = queries[1, k], queries[2, k]
    for j in range(lo, hi):
        w = window[k, j]
        t0, t1, t2 = w - q0, w - q1, w - q2
        out[row, j] += t0 * t0
        out[row + uintp(2), j] += t1 * t1
        out[row + uintp(4), j] += t2 * t2


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _sqdist(window, queries, nq, lo, hi, x_dim, out):
    """Squared x and y distances of the first ``nq`` (1 or 3) queries to the
    window slots ``lo..hi-1``.

    ``window`` is ``[d, W]``, ``queries`` ``[>= nq, d]``; ``out[2 r]`` and
    ``out[2 r + 1]`` get query ``r``'s x and y parts. One sweep over the slots
    per four coordinates, for all the queries (their partial sums stay in
    registers; ``benchmarks/kernel_phases.py`` times it against a sweep per
    coordinate; a row refreshed alone gets the one-query sweep).
    """
    # Unsigned indices: numba then drops its negative-index wraparound, which
    # would keep LLVM from vectorising these loops.
    ulo, uhi = uintp(lo), uintp(hi)
    for r in range(2 * nq):
        for j in range(ulo, uhi):
            out[r, j] = 0.0
    for part in range(2):
        k = 0 if part == 0 else x_dim
        k_end = x_dim if part == 0 else window.shape[0]
        row = uintp(part)
        while k + 4 <= k_end:
            _sq4(window, queries, nq, k, row, ulo, uhi, out)
            k += 4
        while k < k_end:
            _sq1(window, queries, nq, k, row, ulo, uhi, out)
            k += 1


@njit(cache=True, error_model="numpy")
def _log_rows(window, queries, s1, n, x_dim, cx, cy, sq, log_k, log_kl, nq):
    """log K and log KL, ``[3, W]``, of the first ``nq`` (1 to 3) of 3 queries
    over ages ``< n`` (one query: the one-query sweep).

    Ages ``0..n-1`` are the slots ``s1, s1 + 1, ...`` (mod W): one or two ranges.
    """
    width = window.shape[1]
    for lo, hi in ((s1, min(s1 + n, width)), (0, max(s1 + n - width, 0))):
        if hi <= lo:
            continue
        _sqdist(window, queries, 1 if nq == 1 else 3, lo, hi, x_dim, sq)
        for r in range(uintp(nq)):
            for j in range(uintp(lo), uintp(hi)):
                log_k[r, j] = -cx * sq[2 * r, j]
                log_kl[r, j] = log_k[r, j] - cy * sq[2 * r + 1, j]


@njit(cache=True, error_model="numpy")
def _kernel_rows(
    window, queries, s1, n, x_dim, cx, cy, sq, log_k, log_kl, e_k, e_kl, bits, nq=3
):
    """:func:`_log_rows` and their exps (``e_k``, ``e_kl``)."""
    _log_rows(window, queries, s1, n, x_dim, cx, cy, sq, log_k, log_kl, nq)
    width = window.shape[1]
    for lo, hi in ((s1, min(s1 + n, width)), (0, max(s1 + n - width, 0))):
        for r in range(uintp(nq) if hi > lo else 0):
            _vexp(log_k[r], e_k[r], bits, lo, hi)
            _vexp(log_kl[r], e_kl[r], bits, lo, hi)


@njit(cache=True, error_model="numpy")
def _lse(values, lo, hi):
    top = -np.inf
    for a in range(lo, hi):
        top = max(top, values[a])
    acc = 0.0
    for a in range(lo, hi):
        acc += _exp(values[a] - top)
    return top + math.log(acc)


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "nsz"})
def _shifted_exp_sum(logs, top, lo, hi, tmp, out, bits):
    """sum(exp(logs[lo:hi] - top)), vectorised (:func:`_vexp`; terms at or
    below exp(PLAIN_EXP_MIN) of the largest count 0). ``tmp``, ``out`` [W]
    and ``bits`` are scratch."""
    for i in range(uintp(lo), uintp(hi)):
        tmp[i] = logs[i] - top
    _vexp(tmp, out, bits, lo, hi)
    acc = 0.0
    for i in range(uintp(lo), uintp(hi)):
        acc += out[i]
    return acc


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "nsz"})
def _exact_sums(
    log_k,
    log_kl,
    e_k,
    e_kl,
    s1,
    n_valid,
    n_former,
    mant,
    scale,
    err,
    j,
    halves,
    tmp,
    out,
    bits,
):
    """Row ``j``'s sums A^F, B^F (``halves & 1``), A^C, B^C (``& 2``), exactly.

    ``log_*`` and ``e_* = exp(log_*)`` by slot; ages ``0..n_valid-1`` (slots
    from ``s1``, mod W) are valid, the first ``n_former`` of them the former
    half. A sum below exp(LINEAR_MIN) is taken in the log domain, its
    exponentials vectorised in the scratch ``tmp``, ``out`` ([W]) and ``bits``.
    """
    width = log_k.shape[0]
    for c in range(4):
        if not halves & (1 << (c % 2)):
            continue
        logs = log_k if c < 2 else log_kl
        exps = e_k if c < 2 else e_kl
        a_lo, a_hi = (0, n_former) if c % 2 == 0 else (n_former, n_valid)
        if a_hi == a_lo:  # an empty half
            mant[c, j], scale[c, j], err[c, j] = 0.0, FLOOR, 0.0
            continue
        lin = 0.0
        for lo, hi in _ranges(s1, a_lo, a_hi, width):
            for i in range(lo, hi):
                lin += exps[i]
        if lin >= _LINEAR_TINY:
            mant[c, j], scale[c, j], err[c, j] = lin, 0.0, 8 * _EPS * lin
            continue
        top = -np.inf  # far apart: the sum in the log domain
        for lo, hi in _ranges(s1, a_lo, a_hi, width):
            top = _max_range(logs, lo, hi, top)
        acc = 0.0
        for lo, hi in _ranges(s1, a_lo, a_hi, width):
            acc += _shifted_exp_sum(logs, top, lo, hi, tmp, out, bits)
        mant[c, j], scale[c, j], err[c, j] = 1.0, top + math.log(acc), 8 * _EPS


@njit(cache=True, error_model="numpy")
def _update(mant, scale, err, c, j, on_sub, l_sub, e_sub, on_add, l_add, e_add, eps_t):
    """Sum ``c`` of row ``j``: minus ``exp(l_sub)``, then plus ``exp(l_add)``.

    ``e_*`` is ``exp(l_*)`` (0 below PLAIN_EXP_MIN), used as is by plain sums.
    """
    sc = scale[c, j]
    m = mant[c, j]
    er = err[c, j]
    if sc == 0.0:
        if on_sub:
            m -= e_sub
            er += eps_t * e_sub + _EPS * abs(m)
        if on_add:
            m += e_add
            er += eps_t * e_add + _EPS * m
    else:
        if on_sub:
            t = _exp(l_sub - sc)
            m -= t
            er += eps_t * t + _EPS * abs(m)
        if on_add:
            if l_add <= sc:
                t = _exp(l_add - sc)
                m += t
            else:
                r = _exp(sc - l_add)
                t = 1.0
                m = m * r + t
                er *= r
                sc = l_add
            er += eps_t * t + _EPS * m
    mant[c, j] = m
    scale[c, j] = sc
    err[c, j] = er


@njit(cache=True, error_model="numpy")
def _plain_updates(ms, sc, er, lo, hi, f_sub, e_sub, f_add, e_add, eps_t):
    """:func:`_update` of one sum on rows ``lo..hi-1`` whose scale is 0.

    ``ms``, ``sc``, ``er`` are the sum's ``[W]`` rows; ``f_sub`` and ``f_add``
    (1.0 or 0.0) say whether ``e_sub`` is taken out and ``e_add`` put in.
    Branch-free, so vectorised; the arithmetic is :func:`_update`'s plain case
    (a term with flag 0 changes nothing). Sums on a log scale are left as they
    are; returns their count.
    """
    n_log = 0
    for j in range(uintp(lo), uintp(hi)):
        m, e = ms[j], er[j]
        m1 = m - f_sub * e_sub[j]
        e1 = e + f_sub * (eps_t * e_sub[j] + _EPS * abs(m1))
        m2 = m1 + f_add * e_add[j]
        e2 = e1 + f_add * (eps_t * e_add[j] + _EPS * m2)
        plain = sc[j] == 0.0
        ms[j] = m2 if plain else m
        er[j] = e2 if plain else e
        n_log += 0 if plain else 1
    return n_log


@njit(cache=True, error_model="numpy")
def _stale_flags(ms, sc, er, lo, hi, former, rtol, flags):
    """``flags[j]``: the halves (bit 1 F, bit 2 C) whose sums of row ``j`` have
    an error bound past ``rtol`` (F only if ``former``), rows ``lo..hi-1``.

    Vectorised. Returns the number of flagged rows and of plain sums below
    ``exp(LINEAR_MIN)`` (which move to their log scale).
    """
    n_flagged = 0
    n_tiny = 0
    f_on = 1 if former else 0
    for j in range(uintp(lo), uintp(hi)):
        s_f = (er[0, j] > rtol * ms[0, j]) | (er[2, j] > rtol * ms[2, j])
        s_c = (er[1, j] > rtol * ms[1, j]) | (er[3, j] > rtol * ms[3, j])
        h = f_on * (1 if s_f else 0) + (2 if s_c else 0)
        flags[j] = h
        n_flagged += 1 if h else 0
        for c in range(4):
            m = ms[c, j]
            n_tiny += 1 if sc[c, j] == 0.0 and 0.0 < m < _LINEAR_TINY else 0
    return n_flagged, n_tiny


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "nsz"})
def _plain_reward_sums(ms, sc, lo, hi, former, lin):
    """Adds the plain reward ratios of rows ``lo..hi-1`` to ``lin`` (F rows
    if ``former``, else C rows; see the divergence in :func:`step_kernel`):
    each term whose sums are all on scale 0; the others are left to
    :func:`_log_reward_terms`.

    Vectorised (re-associated sums, a select per term). Returns the number of
    terms left out.
    """
    own, other = (0, 1) if former else (1, 0)
    g = 0 if former else 2
    s_own = 0.0
    s_other = 0.0
    n_log = 0
    for j in range(uintp(lo), uintp(hi)):
        a_own = ms[own, j]
        plain_own = sc[own, j] == 0.0 and sc[own + 2, j] == 0.0
        plain_other = (
            sc[own, j] == 0.0 and sc[other, j] == 0.0 and sc[other + 2, j] == 0.0
        )
        r_own = ms[own + 2, j] / (a_own * a_own)
        r_other = ms[other + 2, j] / (ms[other, j] * a_own)
        s_own += r_own if plain_own else 0.0
        s_other += r_other if plain_other else 0.0
        n_log += (0 if plain_own else 1) + (0 if plain_other else 1)
    lin[g] += s_own
    lin[g + 1] += s_other
    return n_log


@njit(cache=True, error_model="numpy")
def _log_reward_terms(ms, sc, lo, hi, g, logs, count):
    """The reward terms of rows ``lo..hi-1`` (group ``g``: 0 F rows, 2 C
    rows) that :func:`_plain_reward_sums` left out, as logs."""
    own, other = (0, 1) if g == 0 else (1, 0)  # A of its part, the other
    b_own, b_other = own + 2, other + 2
    for j in range(uintp(lo), uintp(hi)):
        if sc[own, j] != 0.0 or sc[b_own, j] != 0.0:
            logs[g, count[g]] = _term(ms, sc, b_own, own, own, j)
            count[g] += 1
        if sc[own, j] != 0.0 or sc[other, j] != 0.0 or sc[b_other, j] != 0.0:
            logs[g + 1, count[g + 1]] = _term(ms, sc, b_other, other, own, j)
            count[g + 1] += 1


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "nsz", "nnan", "ninf"})
def _max_range(values, lo, hi, top):
    """max(top, values[lo:hi]) of finite values; vectorised."""
    for j in range(uintp(lo), uintp(hi)):
        top = max(top, values[j])
    return top


@njit(cache=True, error_model="numpy")
def _term(ms, sc, b, a1, a2, j):
    """log(B / (A1 A2)) of row ``j``'s sums (any scales).

    One log of the mantissas' ratio: ``a2`` is the row's own half, whose
    A >= 1 (the row's own kernel value), so dividing by it cannot overflow;
    three logs where the ratio still leaves the normal floats."""
    m_b, m_1, m_2 = max(ms[b, j], _TINY), max(ms[a1, j], _TINY), max(ms[a2, j], _TINY)
    shift = sc[b, j] - sc[a1, j] - sc[a2, j]
    ratio = (m_b / m_1) / m_2
    if _TINY <= ratio <= _HUGE:
        return math.log(ratio) + shift
    return math.log(m_b) - math.log(m_1) - math.log(m_2) + shift


@njit(cache=True, error_model="numpy")
def _scratch(dim, width):
    """The per-call scratch of :func:`step_kernel`, by slot: kernel rows of
    o, m, p (then of refreshed rows), stale rows, reward terms."""
    return (
        np.empty((6, width)),  # sq: squared x and y distances of 3 queries
        np.empty((3, width)),  # log_k
        np.empty((3, width)),  # log_kl
        np.empty((3, width)),  # e_k = exp(log_k)
        np.empty((3, width)),  # e_kl
        np.empty(width, dtype=np.int64),  # bits (of _vexp)
        np.empty((3, dim)),  # queries
        np.empty(width, dtype=np.int64),  # stale rows
        np.empty(width, dtype=np.int64),  # their stale halves
        np.empty(width, dtype=np.int64),  # one group of them
        np.empty(width, dtype=np.int64),  # flags: stale halves, by slot
        np.empty((4, width + 1)),  # logs: reward terms in the log domain
        np.empty(4),  # lin: ... and those summed as plain floats
        np.empty(4, dtype=np.int64),  # count of logs per group
        np.empty(4),  # total per group
        np.empty(dim),  # zc: the new transition, anchored
        np.empty((4, width)),  # sums of "overlap" (_overlap_sums): mantissas
        np.empty((4, width)),  # ... and log scales
    )


@njit(cache=True, error_model="numpy")
def _push(state, n, z, x_dim, cx, cy, zc, newest=False):
    """Where the new transition of env ``n`` goes (phase 1): the ring's
    geometry after the step, the anchored transition ``zc`` and its norms,
    and the error bound of one kernel term. The former part of ``L``
    transitions is the oldest ``L // 2`` (halves) or, with ``newest``, the
    oldest ``L - 1`` (the current part is the newest transition alone)."""
    window, anchor, sqnorm, start, length = (
        state[0],
        state[1],
        state[2],
        state[3],
        state[4],
    )
    width = window.shape[2]
    dim = window.shape[1]
    L, s = length[n], start[n]
    full = L == width
    L1 = L - 1 if full else L  # held once o has left
    s1 = (s + 1) % width if full else s
    if newest:
        nf = max(L - 1, 0) - (1 if full else 0)  # former count once o has left
    else:
        nf = L // 2 - (1 if full else 0)
    L2 = L1 + 1
    nf2 = L2 - 1 if newest else L2 // 2
    move = nf2 > nf  # m, the oldest of the current half, joins the former
    if L1 == 0:
        anchor[n, :] = z[n, :]
    zx = zy = 0.0
    for k in range(dim):
        zc[k] = z[n, k] - anchor[n, k]
        if k < x_dim:
            zx += zc[k] * zc[k]
        else:
            zy += zc[k] * zc[k]
    # relative error of one kernel term (the torch step's bound)
    mx, my = zx, zy
    for lo, hi in _ranges(s, 0, L, width):
        mx = _max_range(sqnorm[n, 0], lo, hi, mx)
        my = _max_range(sqnorm[n, 1], lo, hi, my)
    eps_t = 4 * _EPS * (1.0 + 2 * cx * mx + 2 * cy * my)
    return full, move, s, s1, L1, L2, nf, nf2, zx, zy, eps_t


@njit(cache=True, error_model="numpy")
def _slide_sums(ms, sc, er, s1, L1, full, move, log_k, log_kl, e_k, e_kl, eps_t, c_lo):
    """Every remaining row's sums (phase 2): o leaves F, m moves C -> F, p
    enters C (row m's own sums are recomputed after). Plain sums vectorised,
    then those on a log scale (rare: far-apart data) one by one. A^C and B^C
    only of the rows of age ``c_lo`` on (the others come from the two stacks,
    :func:`_ts_step`, when ``c_lo`` > 0)."""
    width = ms.shape[1]
    f_o = 1.0 if full else 0.0
    f_m = 1.0 if move else 0.0
    n_log = 0
    for lo, hi in _ranges(s1, 0, L1, width):
        n_log += _plain_updates(
            ms[0], sc[0], er[0], lo, hi, f_o, e_k[0], f_m, e_k[1], eps_t
        )
        n_log += _plain_updates(
            ms[2], sc[2], er[2], lo, hi, f_o, e_kl[0], f_m, e_kl[1], eps_t
        )
    for lo, hi in _ranges(s1, min(c_lo, L1), L1, width):
        n_log += _plain_updates(
            ms[1], sc[1], er[1], lo, hi, f_m, e_k[1], 1.0, e_k[2], eps_t
        )
        n_log += _plain_updates(
            ms[3], sc[3], er[3], lo, hi, f_m, e_kl[1], 1.0, e_kl[2], eps_t
        )
    for a in range(L1 if n_log else 0):
        j = _slot(s1, a, width)
        cross = a >= c_lo  # A^C, B^C here (else from the two stacks)
        lko, lklo, eko, eklo = log_k[0, j], log_kl[0, j], e_k[0, j], e_kl[0, j]
        lkm, lklm, ekm, eklm = log_k[1, j], log_kl[1, j], e_k[1, j], e_kl[1, j]
        lkp, lklp, ekp, eklp = log_k[2, j], log_kl[2, j], e_k[2, j], e_kl[2, j]
        if sc[0, j] != 0.0:
            _update(ms, sc, er, 0, j, full, lko, eko, move, lkm, ekm, eps_t)
        if cross and sc[1, j] != 0.0:
            _update(ms, sc, er, 1, j, move, lkm, ekm, True, lkp, ekp, eps_t)
        if sc[2, j] != 0.0:
            _update(ms, sc, er, 2, j, full, lklo, eklo, move, lklm, eklm, eps_t)
        if cross and sc[3, j] != 0.0:
            _update(ms, sc, er, 3, j, move, lklm, eklm, True, lklp, eklp, eps_t)


@njit(cache=True, error_model="numpy")
def _newest_cross_sums(ms, sc, er, s1, L1, log_k, log_kl, e_k, e_kl, eps_t):
    """``split="newest"``: the current part is p alone, so each former row's
    A^C and B^C (ages ``0..L1-1``) is its kernel value with p, set exactly
    (a sliding update would subtract the previous newest, its whole sum):
    plain where the log is at least LINEAR_MIN, else on its log scale."""
    width = ms.shape[1]
    for lo, hi in _ranges(s1, 0, L1, width):
        for j in range(uintp(lo), uintp(hi)):
            for c, lv, ev in (
                (1, log_k[2, j], e_k[2, j]),
                (3, log_kl[2, j], e_kl[2, j]),
            ):
                if lv >= LINEAR_MIN:
                    ms[c, j], sc[c, j], er[c, j] = ev, 0.0, eps_t * ev
                else:
                    ms[c, j], sc[c, j], er[c, j] = 1.0, lv, eps_t


@njit(cache=True, error_model="numpy")
def _new_rows(
    ms, sc, er, s1, L2, nf2, move, slot_m, slot_p, log_k, log_kl, e_k, e_kl, scratch
):
    """Rows p and m exactly (phase 3), over the new ages 0..L2-1 (p is age
    L1): the kernel rows hold stale values at slot p (o, or nothing),
    replaced here. ``scratch``: :func:`_scratch`'s (its distance rows and
    ``bits`` are free by now)."""
    tmp, out, bits = scratch[0][0], scratch[0][1], scratch[5]
    if move:
        log_k[1, slot_p], log_kl[1, slot_p] = log_k[2, slot_m], log_kl[2, slot_m]
        e_k[1, slot_p], e_kl[1, slot_p] = e_k[2, slot_m], e_kl[2, slot_m]
        log_k[1, slot_m], log_kl[1, slot_m], e_k[1, slot_m], e_kl[1, slot_m] = (
            0.0,
            0.0,
            1.0,
            1.0,
        )
        _exact_sums(
            log_k[1], log_kl[1], e_k[1], e_kl[1], s1, L2, nf2, ms, sc, er, slot_m,
            3, tmp, out, bits,
        )  # fmt: skip
    log_k[2, slot_p], log_kl[2, slot_p], e_k[2, slot_p], e_kl[2, slot_p] = (
        0.0,
        0.0,
        1.0,
        1.0,
    )
    _exact_sums(
        log_k[2], log_kl[2], e_k[2], e_kl[2], s1, L2, nf2, ms, sc, er, slot_p,
        3, tmp, out, bits,
    )  # fmt: skip


@njit(cache=True, error_model="numpy")
def _refresh(win, ms, sc, er, s1, L2, nf2, x_dim, cx, cy, rtol, scratch):
    """Rows whose error bound grew past rtol (cancellation) recomputed (phase
    4); a plain sum that shrank below exp(LINEAR_MIN) takes its log scale.
    Returns the number of rows recomputed."""
    sq, log_k, log_kl, e_k, e_kl, bits, queries = scratch[:7]
    stale, stale_halves, stale_group, flags = scratch[7:11]
    width = win.shape[1]
    # (Flags vectorised; rows collected one by one only if there are any.)
    n_stale = n_flagged = n_tiny = 0
    for lo, hi in _ranges(s1, 0, L2, width):  # an empty F needs no sums
        nfl, nti = _stale_flags(ms, sc, er, lo, hi, nf2 > 0, rtol, flags)
        n_flagged += nfl
        n_tiny += nti
    for a in range(L2 if n_flagged or n_tiny else 0):
        j = _slot(s1, a, width)
        if flags[j]:
            stale[n_stale], stale_halves[n_stale] = j, flags[j]
            n_stale += 1
            continue
        for c in range(4):
            m = ms[c, j]
            if sc[c, j] == 0.0 and 0.0 < m < _LINEAR_TINY:
                ms[c, j], sc[c, j], er[c, j] = 1.0, math.log(m), er[c, j] / m
    # Recompute them three rows per sweep, over the half their stale sums
    # need (cancellation hits cross sums: A^C, B^C of F rows and A^F, B^F
    # of C rows), or the whole window.
    for halves in (1, 2, 3):
        group = 0
        for i in range(n_stale):
            if stale_halves[i] == halves:
                stale_group[group] = stale[i]
                group += 1
        a_lo = nf2 if halves == 2 else 0
        a_hi = nf2 if halves == 1 else L2
        lo_slot = s1 + a_lo - (width if s1 + a_lo >= width else 0)
        for first in range(0, group, 3):
            for r in range(3):
                queries[r, :] = win[:, stale_group[min(first + r, group - 1)]]
            nq = min(3, group - first)
            _kernel_rows(
                win,
                queries,
                lo_slot,
                a_hi - a_lo,
                x_dim,
                cx,
                cy,
                sq,
                log_k,
                log_kl,
                e_k,
                e_kl,
                bits,
                nq,
            )
            for r in range(nq):
                j = stale_group[first + r]
                if halves == 3:  # the row's own slot: K(j, j) = 1
                    log_k[r, j], log_kl[r, j] = 0.0, 0.0
                    e_k[r, j], e_kl[r, j] = 1.0, 1.0
                _exact_sums(
                    log_k[r],
                    log_kl[r],
                    e_k[r],
                    e_kl[r],
                    s1,
                    L2,
                    nf2,
                    ms,
                    sc,
                    er,
                    j,
                    halves,
                    sq[0],
                    sq[1],
                    bits,
                )
    return n_stale


@njit(cache=True, error_model="numpy")
def _divergence(ms, sc, s1, L2, nf2, c_lo, scratch):
    """The divergence (log S_f - log X_fc) + (log S_c - log X_cf) (phase 5)
    of F rows (ages ``0..nf2-1``) and C rows (ages ``c_lo..L2-1``: ``nf2``
    for disjoint parts, ``0`` for ``"overlap"``): the terms of plain rows as
    ratios (A^F >= 1 on F rows, A^C >= 1 on C rows), the others as logs.
    Groups: 0 S_f, 1 X_fc (F rows), 2 S_c, 3 X_cf (C rows)."""
    logs, lin, count, total = scratch[11], scratch[12], scratch[13], scratch[14]
    width = ms.shape[1]
    lin[:] = 0.0
    count[:] = 0
    n_log = 0
    for lo, hi in _ranges(s1, 0, nf2, width):
        n_log += _plain_reward_sums(ms, sc, lo, hi, True, lin)
    for lo, hi in _ranges(s1, c_lo, L2, width):
        n_log += _plain_reward_sums(ms, sc, lo, hi, False, lin)
    if n_log:  # some sums on a log scale: those terms one by one
        for lo, hi in _ranges(s1, 0, nf2, width):
            _log_reward_terms(ms, sc, lo, hi, 0, logs, count)
        for lo, hi in _ranges(s1, c_lo, L2, width):
            _log_reward_terms(ms, sc, lo, hi, 2, logs, count)
    for g in range(4):
        if lin[g] > 0.0:
            logs[g, count[g]] = math.log(lin[g])
            count[g] += 1
        total[g] = _lse(logs[g], 0, count[g])
    return (total[0] - total[1]) + (total[2] - total[3])


@njit(cache=True, error_model="numpy")
def _overlap_sums(ms, sc, s1, L2, cm, cs):
    """``split="overlap"`` from the state of ``"newest"``: rows 0 and 2 of
    ``(cm, cs)`` are each row's A^F and B^F, rows 1 and 3 its sums over the
    whole window, A^F + A^N and B^F + B^N (N: the newest transition, whose
    kernel values ``"newest"`` holds as the cross sums). Sums of positive
    terms: no cancellation; a log-add where either is on a log scale."""
    width = ms.shape[1]
    for lo, hi in _ranges(s1, 0, L2, width):
        for j in range(uintp(lo), uintp(hi)):
            for f in (0, 2):
                c = f + 1
                cm[f, j], cs[f, j] = ms[f, j], sc[f, j]
                if sc[f, j] == 0.0 and sc[c, j] == 0.0:
                    cm[c, j], cs[c, j] = ms[f, j] + ms[c, j], 0.0
                else:
                    l_f = math.log(max(ms[f, j], _TINY)) + sc[f, j]
                    l_c = math.log(max(ms[c, j], _TINY)) + sc[c, j]
                    top = max(l_f, l_c)
                    cm[c, j] = _exp(l_f - top) + _exp(l_c - top)
                    cs[c, j] = top


# -- The current half's cross sums without subtraction (the "two stacks") --
#
# Every row's A^C and B^C lose the oldest current transition, m, when it
# moves to the former half. On data whose kernel sums are dominated by
# neighbours in time (a random walk with steps of the order of sigma) that
# term dominates the cross sums of every former row, so that subtracting it
# cancels them all and the step refreshes most of the former half, O(tau^2 d).
# The two stacks hold those sums as sums of positive terms only: at a
# rebuild, the current half's columns become the *front block*, and for each
# row of the window and each offset ``o`` the suffix sum over the block's
# columns ``o..`` (SUF); the columns pushed since are the *back stack*, whose
# sum per row (RUN) only grows. A former row's cross sum is then SUF at the
# number of block columns that moved to the former half, plus RUN: exact,
# whatever left. The block is rebuilt (from the window) when its last column
# has moved; rows pushed after a rebuild are current rows until the next one.
# Each sum is held as ``(m, c)``, value ``m * exp(c)``, ``m >= 1`` (a
# streaming logsumexp), so far-apart data cannot underflow. Cost: one kernel
# row per step amortised (a rebuild sweeps the block's columns), and
# 4 (W / 2 + 2) W doubles per env.

# ts_meta columns
_TS_VALID, _TS_FIRST, _TS_LEN, _TS_PTR, _TS_START, _TS_LENGTH, _TS_ON = range(7)
#: The stacks cost about as much per step as refreshing 5 to 10 rows, so an
#: env takes them (for the rest of its episode) once its refreshed rows per
#: step, averaged with weight TS_DECAY per step, exceed TS_ON_ROWS: never on
#: the MuJoCo envs' random-action windows, whose refreshes come in bursts
#: (``benchmarks/walk_refresh.py``).
TS_DECAY = 0.99
TS_ON_ROWS = 12.0


@njit(cache=True, error_model="numpy")
def _fold(m_in, c_in, logs, m_out, c_out, lo, hi, x, out, bits):
    """``(m_out, c_out)[j] = (m_in, c_in)[j] + exp(logs[j])`` on slots
    ``lo..hi-1``, as streaming logsumexps (an empty sum is ``(0, FLOOR)``);
    the exponentials vectorised (:func:`_vexp`, scratch ``x``, ``out``,
    ``bits``)."""
    for j in range(uintp(lo), uintp(hi)):
        x[j] = -abs(logs[j] - c_in[j])
    _vexp(x, out, bits, lo, hi)
    for j in range(uintp(lo), uintp(hi)):
        e, m, c, v = out[j], m_in[j], c_in[j], logs[j]
        below = v <= c
        m_out[j] = m + e if below else m * e + 1.0
        c_out[j] = c if below else v


@njit(cache=True, error_model="numpy")
def _ts_rebuild(win, s1, L2, nf2, x_dim, cx, cy, scratch, ts, n):
    """The current half (ages ``nf2..L2-1``) as the front block of env ``n``:
    the suffix sums of every window row over its columns, an empty back
    stack."""
    suf_km, suf_kc, suf_lm, suf_lc = ts[0][n], ts[1][n], ts[2][n], ts[3][n]
    run_km, run_kc, run_lm, run_lc = ts[4][n], ts[5][n], ts[6][n], ts[7][n]
    meta = ts[8][n]
    sq, log_k, log_kl, bits, queries = (
        scratch[0], scratch[1], scratch[2], scratch[5], scratch[6]
    )  # fmt: skip
    width = win.shape[1]
    n_block = L2 - nf2
    first = _slot(s1, nf2, width)
    for j in range(width):
        suf_km[n_block, j], suf_kc[n_block, j] = 0.0, FLOOR
        suf_lm[n_block, j], suf_lc[n_block, j] = 0.0, FLOOR
        run_km[j], run_kc[j], run_lm[j], run_lc[j] = 0.0, FLOOR, 0.0, FLOOR
    o = n_block
    while o > 0:  # columns from the newest, three per sweep
        nq = min(3, o)
        for r in range(nq):
            slot = _slot(first, o - 1 - r, width)
            for k in range(win.shape[0]):
                queries[r, k] = win[k, slot]
        # Column q's suffixes are read only by rows older than it (ages <
        # nf2 + q: the former rows, and block columns that will have moved
        # while q has not), so each column is swept and folded over those.
        _log_rows(win, queries, s1, nf2 + o - 1, x_dim, cx, cy, sq, log_k, log_kl, nq)
        for r in range(nq):
            q = o - 1 - r
            for lo, hi in _ranges(s1, 0, nf2 + q, width):
                _fold(
                    suf_km[q + 1], suf_kc[q + 1], log_k[r], suf_km[q], suf_kc[q],
                    lo, hi, sq[0], sq[1], bits,
                )  # fmt: skip
                _fold(
                    suf_lm[q + 1], suf_lc[q + 1], log_kl[r], suf_lm[q], suf_lc[q],
                    lo, hi, sq[0], sq[1], bits,
                )  # fmt: skip
        o -= nq
    meta[_TS_VALID], meta[_TS_FIRST] = 1, first
    meta[_TS_LEN], meta[_TS_PTR] = n_block, 0


@njit(cache=True, error_model="numpy")
def _ts_cross_sums(ms, sc, er, suf_m, suf_c, run_m, run_c, c, lo, hi, x, out, bits):
    """Sum ``c`` (A^C or B^C) of rows ``lo..hi-1`` from the two stacks:
    ``suf_*`` is the front block's suffix at the current offset, ``run_*``
    the back stack. Plain (scale 0) when its log scale is at least
    LINEAR_MIN, as an exact sum."""
    for j in range(uintp(lo), uintp(hi)):
        x[j] = -abs(suf_c[j] - run_c[j])
    _vexp(x, out, bits, lo, hi)
    for j in range(uintp(lo), uintp(hi)):
        e, m1, c1, m2, c2 = out[j], suf_m[j], suf_c[j], run_m[j], run_c[j]
        first = c1 >= c2
        m = m1 + m2 * e if first else m1 * e + m2
        x[j] = c1 if first else c2
        out[j] = m
    for j in range(uintp(lo), uintp(hi)):  # the scales, for the plain ones
        ms[c, j] = out[j]
        sc[c, j] = x[j]
    _vexp(x, out, bits, lo, hi)
    for j in range(uintp(lo), uintp(hi)):
        m, scale = ms[c, j], sc[c, j]
        plain = scale >= LINEAR_MIN
        value = m * out[j]
        ms[c, j] = value if plain else m
        sc[c, j] = 0.0 if plain else scale
        er[c, j] = 8 * _EPS * (value if plain else m)


@njit(cache=True, error_model="numpy")
def _ts_step(ms, sc, er, s1, L1, nf2, move, slot_m, log_k, log_kl, scratch, ts, n):
    """Phase 3b: m left the front block (if it moved), p joins the back
    stack, and the former rows' A^C, B^C are read from the two stacks.
    Returns False (the stacks are then invalid) if m is not the block's
    next column."""
    meta = ts[8][n]
    width = ms.shape[1]
    if move:
        if slot_m != _slot(meta[_TS_FIRST], meta[_TS_PTR], width):
            meta[_TS_VALID] = 0
            return False
        meta[_TS_PTR] += 1
    sq, bits = scratch[0], scratch[5]
    run_km, run_kc, run_lm, run_lc = ts[4][n], ts[5][n], ts[6][n], ts[7][n]
    for lo, hi in _ranges(s1, 0, L1, width):  # p's kernel row: row 2
        _fold(run_km, run_kc, log_k[2], run_km, run_kc, lo, hi, sq[0], sq[1], bits)
        _fold(run_lm, run_lc, log_kl[2], run_lm, run_lc, lo, hi, sq[0], sq[1], bits)
    ptr = meta[_TS_PTR]
    suf_km, suf_kc, suf_lm, suf_lc = ts[0][n], ts[1][n], ts[2][n], ts[3][n]
    for lo, hi in _ranges(s1, 0, nf2, width):
        _ts_cross_sums(
            ms, sc, er, suf_km[ptr], suf_kc[ptr], run_km, run_kc, 1, lo, hi,
            sq[0], sq[1], bits,
        )  # fmt: skip
        _ts_cross_sums(
            ms, sc, er, suf_lm[ptr], suf_lc[ptr], run_lm, run_lc, 3, lo, hi,
            sq[0], sq[1], bits,
        )  # fmt: skip
    return True


@njit(cache=True, error_model="numpy")
def step_kernel(
    state,
    z,
    active,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    out,
    env_lo,
    env_hi,
    ts,
    use_ts,
    split_code=SPLIT_HALVES,
):
    """One step of envs ``env_lo..env_hi-1``, in place; see
    :func:`torchrl_maxconddiv.incremental.step`.

    ``state`` is the tuple of state arrays, in the order of
    ``incremental.SlidingState`` (float64, int64 for ``start`` and
    ``length``), ``z`` ``[N, d]`` float64, ``active`` ``[N]`` bool; ``out``
    is ``(reward, refreshed)``: ``reward[n]`` gets the divergence,
    ``refreshed[n]`` the number of rows recomputed exactly because of their
    error bound. The phases: :func:`_push`, the kernel rows of o, m, p,
    :func:`_slide_sums`, :func:`_new_rows`, with ``use_ts`` the two stacks
    (:func:`_ts_step`; ``ts`` their arrays, rebuilt by :func:`_ts_rebuild`
    when their block is used up or the window changed outside this kernel),
    :func:`_refresh`, clearing the slots outside the window,
    :func:`_divergence`. ``split_code``: :data:`SPLIT_CODES` of the split
    (``"overlap"`` steps the state of ``"newest"``; only its divergence
    differs, :func:`_overlap_sums`).
    """
    window, sqnorm, start, length = state[0], state[2], state[3], state[4]
    mant, scale, err = state[5], state[6], state[7]
    reward, refreshed = out
    dim, width = window.shape[1:]
    cx = 0.5 / (sigma * sigma)
    cy = 0.5 / (sigma_y * sigma_y)
    scratch = _scratch(dim, width)
    sq, log_k, log_kl, e_k, e_kl, bits, queries = scratch[:7]
    zc = scratch[15]
    newest = split_code != SPLIT_HALVES
    for n in range(env_lo, env_hi):
        reward[n] = 0.0
        refreshed[n] = 0
        if not active[n]:
            continue
        win, ms, sc, er = window[n], mant[n], scale[n], err[n]
        full, move, s, s1, L1, L2, nf, nf2, zx, zy, eps_t = _push(
            state, n, z, x_dim, cx, cy, zc, newest
        )
        slot_m = (s1 + nf) % width
        slot_p = (s1 + L1) % width
        ts_on = False
        if use_ts and not newest:
            meta = ts[8][n]
            if L1 == 0:  # a new episode: its own choice
                meta[_TS_ON], ts[9][n] = 0, 0.0
            same = meta[_TS_START] == s and meta[_TS_LENGTH] == length[n]
            ts_on = meta[_TS_ON] == 1 and meta[_TS_VALID] == 1 and same and L1 > 0
            if ts_on and move:  # m must be the front block's next column
                ts_on = slot_m == _slot(meta[_TS_FIRST], meta[_TS_PTR], width)
            meta[_TS_VALID] = 1 if ts_on else 0

        # kernel rows of o (leaving), m (moving C -> F), p (new) over ages < L1
        for k in range(dim):
            queries[0, k] = win[k, s] if full else zc[k]
            queries[1, k] = win[k, slot_m] if move else zc[k]
            queries[2, k] = zc[k]
        _kernel_rows(
            win, queries, s1, L1, x_dim, cx, cy, sq, log_k, log_kl, e_k, e_kl, bits
        )
        _slide_sums(
            ms, sc, er, s1, L1, full, move, log_k, log_kl, e_k, e_kl, eps_t,
            L1 if newest else (nf2 if ts_on else 0),
        )  # fmt: skip
        if newest:  # every row but p is former: its cross sums are p's kernel
            _newest_cross_sums(ms, sc, er, s1, L1, log_k, log_kl, e_k, e_kl, eps_t)
        _new_rows(
            ms, sc, er, s1, L2, nf2, move, slot_m, slot_p, log_k, log_kl, e_k, e_kl,
            scratch,
        )  # fmt: skip
        if ts_on:
            _ts_step(
                ms, sc, er, s1, L1, nf2, move, slot_m, log_k, log_kl, scratch, ts, n
            )
        win[:, slot_p] = zc
        sqnorm[n, 0, slot_p] = zx
        sqnorm[n, 1, slot_p] = zy
        refreshed[n] = _refresh(
            win, ms, sc, er, s1, L2, nf2, x_dim, cx, cy, rtol, scratch
        )
        for a in range(L2, width):  # slots outside the window hold nothing
            j = _slot(s1, a, width)
            for c in range(4):
                ms[c, j], sc[c, j], er[c, j] = 0.0, FLOOR, 0.0
        start[n] = s1
        length[n] = L2
        if use_ts and not newest:
            meta = ts[8][n]
            ts[9][n] = TS_DECAY * ts[9][n] + (1.0 - TS_DECAY) * refreshed[n]
            if ts[9][n] > TS_ON_ROWS:
                meta[_TS_ON] = 1
            if meta[_TS_ON] == 1 and (not ts_on or meta[_TS_PTR] == meta[_TS_LEN]):
                _ts_rebuild(win, s1, L2, nf2, x_dim, cx, cy, scratch, ts, n)
            meta[_TS_START], meta[_TS_LENGTH] = s1, L2
        if L2 >= 2 and split_code == SPLIT_OVERLAP:  # C: the whole window
            cm, cs = scratch[16], scratch[17]
            _overlap_sums(ms, sc, s1, L2, cm, cs)
            reward[n] = _divergence(cm, cs, s1, L2, nf2, 0, scratch)
        elif L2 >= 2:
            reward[n] = _divergence(ms, sc, s1, L2, nf2, nf2, scratch)


@njit(cache=True, error_model="numpy", inline="always")
def _put(z, col, part):
    finite = True
    for n in range(part.shape[0]):
        for k in range(part.shape[1]):
            v = np.float64(part[n, k])
            finite &= math.isfinite(v)
            z[n, col + k] = v
    return finite


@njit(cache=True, error_model="numpy")
def gather(z, s_t, a_t, s_next):
    """``z[n] = (s_t, a_t, s_{t+1})`` of env ``n`` in float64, from ``[N, .]``
    arrays of any numeric dtypes; False (``z`` then partly written) if a value
    is NaN or infinite. One pass instead of a cat, a cast and a check."""
    finite = _put(z, 0, s_t)
    finite &= _put(z, s_t.shape[1], a_t)
    return _put(z, s_t.shape[1] + a_t.shape[1], s_next) & finite


# prepare_step's outcomes
READY, NONFINITE_INPUT, BAD_SHAPES = 0, 1, 2


@njit(cache=True, error_model="numpy")
def prepare_step(z, s_t, a_t, s_next, step_mask, ended, active, ends):
    """A step's inputs from the transition's parts, checked: the first half of
    the transform's per-step path (:func:`step_and_end` is the second).

    ``s_t``, ``a_t``, ``s_next`` are ``[N, .]`` of any numeric dtypes,
    gathered into ``z``; ``step_mask`` and ``ended`` ``[N, k]`` bool, reduced
    into ``active`` and ``ends`` ``[N]`` (an env steps if any of its
    ``step_mask`` entries is set, and its window is emptied after the step if
    any ``ended`` entry is set and it stepped; ``k = 0`` ends none). Returns
    ``READY``, ``NONFINITE_INPUT`` or ``BAD_SHAPES``. (Compiled per dtype;
    kept apart from the parallel step, whose compilation takes seconds.)
    """
    n_envs = z.shape[0]
    if (
        s_t.shape[0] != n_envs
        or a_t.shape[0] != n_envs
        or s_next.shape[0] != n_envs
        or s_t.shape[1] + a_t.shape[1] + s_next.shape[1] != z.shape[1]
        or step_mask.shape[0] != n_envs
        or ended.shape[0] != n_envs
    ):
        return BAD_SHAPES
    if not gather(z, s_t, a_t, s_next):
        return NONFINITE_INPUT
    for n in range(n_envs):
        on = False
        for k in range(step_mask.shape[1]):
            on |= step_mask[n, k]
        end = False
        for k in range(ended.shape[1]):
            end |= ended[n, k]
        active[n] = on
        ends[n] = end and on
    return READY


@njit(cache=True, error_model="numpy")
def _end_windows(length, ends, reward):
    """Empties the windows of ``ends``; whether every reward is finite."""
    finite = True
    for n in range(ends.shape[0]):
        if ends[n]:
            length[n] = 0
        finite &= math.isfinite(reward[n])
    return finite


@njit(cache=True, error_model="numpy", parallel=True)
def step_and_end(
    state,
    z,
    active,
    ends,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    reward,
    refreshed,
    ts,
    use_ts,
    split_code,
    n_chunks,
):
    """:func:`step_kernel` of the ``active`` envs, split into ``n_chunks``
    parallel chunks (same arithmetic per env, bit-identical), then empties the
    windows of ``ends``; returns whether every reward is finite (never not,
    from finite inputs). The parallel per-step entry: numba starts its
    threads only when a parallel function is called from Python, so it must
    not be called from other jitted code; one chunk takes
    :func:`step_and_end_serial`, which starts none.
    """
    n_envs = z.shape[0]
    out = (reward, refreshed)
    for c in prange(n_chunks):
        lo, hi = c * n_envs // n_chunks, (c + 1) * n_envs // n_chunks
        step_kernel(
            state, z, active, x_dim, sigma, sigma_y, rtol, out, lo, hi, ts, use_ts,
            split_code,
        )  # fmt: skip
    return _end_windows(state[4], ends, reward)


@njit(cache=True, error_model="numpy")
def step_and_end_serial(
    state,
    z,
    active,
    ends,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    reward,
    refreshed,
    ts,
    use_ts,
    split_code,
    n_chunks,
):
    """:func:`step_and_end` in the calling thread (``n_chunks`` is ignored)."""
    out = (reward, refreshed)
    n = z.shape[0]
    step_kernel(
        state, z, active, x_dim, sigma, sigma_y, rtol, out, 0, n, ts, use_ts, split_code
    )
    return _end_windows(state[4], ends, reward)


@njit(cache=True, error_model="numpy")
def _trajectory_chunk(
    state,
    z,
    done,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    reward,
    refreshed,
    ts,
    use_ts,
    split_code,
    lo,
    hi,
):
    """Envs ``lo:hi`` of :func:`trajectory_step` through all ``T`` steps."""
    steps, n_envs = z.shape[0], z.shape[1]
    length = state[4]
    active = np.ones(n_envs, dtype=np.bool_)
    step_refreshed = np.empty(n_envs, dtype=np.int64)
    for n in range(lo, hi):
        refreshed[n] = 0
    for t in range(steps):
        out = (reward[t], step_refreshed)
        step_kernel(
            state, z[t], active, x_dim, sigma, sigma_y, rtol, out, lo, hi, ts, use_ts,
            split_code,
        )  # fmt: skip
        for n in range(lo, hi):
            refreshed[n] += step_refreshed[n]
            if done[t, n]:
                length[n] = 0


@njit(cache=True, error_model="numpy")
def _all_finite(reward):
    finite = True
    for t in range(reward.shape[0]):
        for n in range(reward.shape[1]):
            finite &= math.isfinite(reward[t, n])
    return finite


@njit(cache=True, error_model="numpy", parallel=True)
def trajectory_step(
    state,
    z,
    done,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    reward,
    refreshed,
    ts,
    use_ts,
    split_code,
    n_chunks,
):
    """``T`` steps of every env: ``z`` ``[T, N, d]`` float64, ``done`` ``[T, N]``
    bool (an env's window is emptied after a step where it is set).

    ``reward`` ``[T, N]`` gets the rewards, ``refreshed`` ``[N]`` the rows
    recomputed in all. The envs are split into ``n_chunks`` parallel chunks,
    each stepping its envs through all ``T`` steps (their state stays in that
    core's cache). Returns whether every reward is finite. One chunk takes
    :func:`trajectory_step_serial`.
    """
    n_envs = z.shape[1]
    for c in prange(n_chunks):
        lo = c * n_envs // n_chunks
        hi = (c + 1) * n_envs // n_chunks
        _trajectory_chunk(
            state, z, done, x_dim, sigma, sigma_y, rtol, reward, refreshed, ts,
            use_ts, split_code, lo, hi,
        )  # fmt: skip
    return _all_finite(reward)


@njit(cache=True, error_model="numpy")
def trajectory_step_serial(
    state,
    z,
    done,
    x_dim,
    sigma,
    sigma_y,
    rtol,
    reward,
    refreshed,
    ts,
    use_ts,
    split_code,
    n_chunks,
):
    """:func:`trajectory_step` in the calling thread (``n_chunks`` is ignored)."""
    n = z.shape[1]
    _trajectory_chunk(
        state, z, done, x_dim, sigma, sigma_y, rtol, reward, refreshed, ts, use_ts,
        split_code, 0, n,
    )  # fmt: skip
    return _all_finite(reward)


#: Window entries (``envs * 2 tau * d``, times the steps of a trajectory) one
#: kernel thread must have to step before a second one starts
#: (``benchmarks/kernel_threads.py`` measures where two threads pay).
WORK_PER_THREAD = 200_000


#: The window splits the kernel steps (``window.split_bounds``): ``"halves"``,
#: ``"newest"`` (the former part all but the newest transition) and
#: ``"overlap"`` (the same former part, against the whole window).
KERNEL_SPLITS = tuple(SPLIT_CODES)

#: The serial twin of each parallel entry.
_SERIAL_TWIN = {
    "step_and_end": "step_and_end_serial",
    "trajectory_step": "trajectory_step_serial",
}


def max_threads() -> int:
    """Threads numba may use (``NUMBA_NUM_THREADS``, the cores by default)."""
    return numba.config.NUMBA_NUM_THREADS


_threads = [0]  # the last count set here (numba.get_num_threads is slow per step)


def set_threads(n: int) -> None:
    """Threads of the parallel kernels from now on (a numba setting)."""
    if _threads[0] != n:
        numba.set_num_threads(n)
        _threads[0] = n


#: The most memory the two stacks of one stepper may take (zeroed pages: the
#: memory of an env is touched only once its stacks are on).
TWO_STACKS_MAX_BYTES = 1 << 30


def two_stack_arrays(n_envs: int, width: int) -> tuple:
    """The two stacks of ``n_envs`` envs of window ``width`` (see
    :func:`_ts_rebuild`): the front block's suffix sums ``(m, c)`` of K and
    KL, ``[N, W // 2 + 2, W]`` each, the back stack's ``[N, W]``, per env
    (valid, first slot, block length, offset, start and length as seen after
    its last step, on) and the running mean of its refreshed rows.
    ``n_envs = 0``: empty arrays (no stacks)."""
    rows = width // 2 + 2
    suf = tuple(np.zeros((n_envs, rows, width)) for _ in range(4))
    run = tuple(np.zeros((n_envs, width)) for _ in range(4))
    meta = np.zeros((max(n_envs, 1), 7), dtype=np.int64)
    return (*suf, *run, meta, np.zeros(max(n_envs, 1)))


def kernel_applies(state) -> bool:
    """Whether the kernel can step ``state`` (a SlidingState): float64 CPU
    tensors that need no gradient."""
    return (
        state.window.device.type == "cpu"
        and state.window.dtype == torch.float64
        and not any(t.requires_grad for t in state)
    )


def _nonfinite_reward() -> RuntimeError:
    return RuntimeError(
        "KernelStepper computed a non-finite reward from finite inputs; "
        "please report this with the window that produced it."
    )


class KernelStepper:
    """The incremental step on this kernel, bound to one state, in place.

    Holds numpy views of the state (made once: callers that step the same
    tensors every env step, like :class:`MaxCondDivTransform`, save their
    conversion). The kernel uses as many threads as ``torch.get_num_threads()``
    (one chunk of envs each) when there are several envs.

    Args:
        state (SlidingState): a float64 CPU state
            (:func:`~torchrl_maxconddiv.incremental.init_state`), stepped in
            place.
        two_stacks (bool, optional): hold the current half's cross sums of
            the former rows in two stacks (suffix sums of a block of columns,
            and the sum of the columns pushed since) once an env's refreshes
            pass :data:`TS_ON_ROWS` rows per step: the same rewards, with a
            cost per step that no longer grows with the data's refreshes (a
            random walk with steps of the order of sigma refreshes most of
            the former half at every step). For steppers kept across steps,
            as :class:`~torchrl_maxconddiv.engine.KernelEngine`'s; off past
            :data:`TWO_STACKS_MAX_BYTES` (``32 N (W / 2 + 2) W`` bytes).
            Defaults to ``False``.
        split (str, optional): how each window is cut into former and
            current (:func:`~torchrl_maxconddiv.window.split_bounds`):
            ``"halves"`` (the default), ``"newest"`` (the current part is
            the newest transition alone: every former row's cross sums are
            its kernel value with it, set exactly at each step; no stacks) or
            ``"overlap"`` (the current part is the whole window: the state of
            ``"newest"``, each row's sums over the window being its former
            sums plus its kernel value with the newest). Per-step stepping
            only (:meth:`step_trajectory` cuts halves).

    Examples:
        >>> import torch
        >>> from torchrl_maxconddiv import incremental as inc
        >>> state = inc.init_state(2, 8, 5)  # 2 envs, 2 tau = 8, d = 3 + 2
        >>> stepper = inc.KernelStepper(state)
        >>> for _ in range(8):
        ...     reward = stepper(torch.randn(2, 5), 3, 1.0, 1.0)
        >>> state.length.tolist(), reward.shape
        ([8, 8], torch.Size([2]))
    """

    def __init__(self, state, two_stacks: bool = False, split: str = "halves") -> None:
        if not kernel_applies(state):
            raise ValueError(
                "backend='cpu_kernel' needs a float64 state on the CPU "
                f"(got {state.window.dtype} on {state.window.device})."
            )
        self.state = state
        self._arrays = tuple(t.numpy() for t in state)  # views: written in place
        n_envs = state.window.shape[0]
        self._everyone = np.ones(n_envs, dtype=bool)
        self._refreshed = np.empty(n_envs, dtype=np.int64)
        self._n_envs = n_envs
        # scratch of step_transitions
        self._z = np.empty(state.window.shape[:2])
        self._active = np.empty(n_envs, dtype=bool)
        self._ends = np.empty(n_envs, dtype=bool)
        self._no_ends = np.zeros(n_envs, dtype=bool)
        self._everyone2d = np.ones((n_envs, 1), dtype=bool)
        self._no_end = np.zeros((n_envs, 0), dtype=bool)
        self._max_threads = max_threads()
        width = state.mant.shape[2]
        stack_bytes = 32 * n_envs * (width // 2 + 2) * width
        if split not in KERNEL_SPLITS:
            raise ValueError(
                f"split must be one of {KERNEL_SPLITS} on this kernel, got {split!r}."
            )
        self.split = split
        self._split_code = SPLIT_CODES[split]
        # (the current part of "newest" is one transition: no stacks to keep)
        self.two_stacks = (
            bool(two_stacks)
            and split == "halves"
            and stack_bytes <= TWO_STACKS_MAX_BYTES
        )
        self._ts = two_stack_arrays(n_envs if self.two_stacks else 0, width)

    def invalidate(self) -> None:
        """Forget the two stacks (they are rebuilt at each env's next step):
        for a caller that wrote the state's windows itself. (A change of an
        env's ``start`` or ``length`` is noticed without it.)"""
        self._ts[8][:, _TS_VALID] = 0

    @property
    def refreshed(self) -> np.ndarray:
        """Rows recomputed exactly at the last step, per env."""
        return self._refreshed

    def __call__(
        self,
        z: Tensor,
        x_dim: int,
        sigma: float,
        sigma_y: float,
        step_mask: Tensor | None = None,
        rtol: float = 1e-9,
    ) -> Tensor:
        """Steps the state with ``z`` ``[N, d]``; returns the rewards ``[N]``."""
        n_envs = self._everyone.shape[0]
        if step_mask is None:
            active = self._everyone
        else:
            active = step_mask.to(device="cpu", dtype=torch.bool).reshape(n_envs)
            active = active.numpy()
        z = z.detach().to(device="cpu", dtype=torch.float64).reshape(n_envs, -1)
        reward = torch.empty(n_envs, dtype=torch.float64)
        inputs = (z.contiguous().numpy(), active, self._no_ends)
        # (finiteness is the caller's to check, as for the torch step)
        self._launch(
            "step_and_end",
            inputs,
            x_dim,
            sigma,
            sigma_y,
            rtol,
            reward.numpy(),
        )
        return reward

    def step_transitions(
        self,
        s_t: Tensor,
        a_t: Tensor,
        s_next: Tensor,
        sigma: float,
        sigma_y: float,
        ended: Tensor | None = None,
        step_mask: Tensor | None = None,
        rtol: float = 1e-9,
    ) -> np.ndarray | None:
        """One step from the transition's parts, then empties the ``ended`` windows.

        The per-env-step path of :class:`MaxCondDivTransform`: ``s_t``, ``a_t``,
        ``s_next`` are ``[N, .]`` CPU tensors of any numeric dtypes, gathered
        into float64 and checked (one compiled pass per dtype), then stepped
        and the ended windows emptied (one float64 call). ``ended`` and
        ``step_mask`` are bool, ``[N]`` or ``[N, ...]`` (an env counts as
        ended / stepping if any of its entries is set; ``ended`` counts where
        the env stepped). Returns the rewards
        ``[N]`` (float64), or ``None``, with the state untouched, if a value is
        NaN or infinite (a non-finite reward from finite inputs, a bug, raises
        a RuntimeError).
        """
        z = self._z
        n_envs = z.shape[0]
        parts = [
            t.detach().numpy() if t.requires_grad else t.numpy()
            for t in (s_t, a_t, s_next)
        ]
        mask = self._everyone2d if step_mask is None else step_mask.numpy()
        end = self._no_end if ended is None else ended.numpy()
        if mask.ndim != 2 or mask.shape[0] != n_envs:
            mask = mask.reshape(n_envs, -1)
        if end.ndim != 2 or end.shape[0] != n_envs:
            end = end.reshape(n_envs, -1)
        if any(p.ndim != 2 for p in parts):
            outcome = BAD_SHAPES
        else:
            outcome = prepare_step(z, *parts, mask, end, self._active, self._ends)
        if outcome == BAD_SHAPES:
            raise ValueError(
                f"step_transitions: s_t, a_t, s_next must be [{n_envs}, .] with "
                f"{z.shape[1]} columns together (the state's d), and ended and "
                f"step_mask [{n_envs}, ...]; got shapes "
                f"{[tuple(t.shape) for t in (s_t, a_t, s_next)]}, "
                f"{end.shape}, {mask.shape}."
            )
        if outcome == NONFINITE_INPUT:
            return None
        reward = np.empty(n_envs)
        x_dim = s_t.shape[1] + a_t.shape[1]
        inputs = (z, self._active, self._ends)
        launched = self._launch(
            "step_and_end", inputs, x_dim, sigma, sigma_y, rtol, reward
        )
        if not launched:
            raise _nonfinite_reward()
        return reward

    def step_trajectory(
        self,
        z: Tensor,
        x_dim: int,
        sigma: float,
        sigma_y: float,
        done: Tensor,
        rtol: float = 1e-9,
    ) -> np.ndarray:
        """``T`` steps of every env in one compiled call: ``z`` ``[N, T, d]``
        (finite), ``done`` ``[N, T]`` bool (the window of an env is emptied
        after its done steps). Returns the rewards ``[N, T]`` (float64); the
        same as ``T`` calls of ``self(z[:, t], ...)`` and ends.

        The path of :class:`MaxCondDivPostProc`: each env's state stays in one
        core's cache over the ``T`` steps.
        """
        n_envs, dim = self._z.shape
        if self.split != "halves":
            raise ValueError("step_trajectory cuts windows into halves only.")
        if z.dim() != 3 or z.shape[0] != n_envs or z.shape[2] != dim:
            raise ValueError(
                f"step_trajectory: z must be [{n_envs}, T, {dim}], got "
                f"{tuple(z.shape)}."
            )
        if tuple(done.shape) != tuple(z.shape[:2]):
            raise ValueError(
                f"step_trajectory: done must be {tuple(z.shape[:2])}, got "
                f"{tuple(done.shape)}."
            )
        zt = z.detach().to(device="cpu", dtype=torch.float64).transpose(0, 1)
        zt = zt.contiguous().numpy()
        done_t = done.to(device="cpu", dtype=torch.bool).T.contiguous().numpy()
        reward = np.empty(zt.shape[:2])
        inputs = (zt, done_t)
        steps = zt.shape[0]
        launched = self._launch(
            "trajectory_step", inputs, x_dim, sigma, sigma_y, rtol, reward, steps
        )
        if not launched:
            raise _nonfinite_reward()
        return np.ascontiguousarray(reward.T)

    def _threads(self, steps: int = 1) -> int:
        """Threads for ``steps`` steps: torch's intra-op setting, at most one per
        env, and one per :data:`WORK_PER_THREAD` of window entries stepped
        (``steps * N * 2 tau * d``): below that, starting numba's threads
        costs more than it saves, and its OpenMP threads spin on a core
        after each call."""
        by_work = steps * self._arrays[0].size // WORK_PER_THREAD
        threads = min(torch.get_num_threads(), self._n_envs, self._max_threads, by_work)
        if threads > 1:
            set_threads(threads)
        return max(threads, 1)

    def _launch(
        self, name, inputs, x_dim, sigma, sigma_y, rtol, reward, steps=1
    ) -> bool:
        """``entry(state arrays, *inputs, scalars, reward, refreshed, threads)``:
        the argument order of the kernels (the state arrays as one tuple).
        ``name`` is the parallel entry's (``"step_and_end"`` or
        ``"trajectory_step"``); one thread takes its serial twin, which starts
        no numba threads. (Looked up in the module at each call, so that a
        patched entry is the one called.)"""
        threads = self._threads(steps)
        entry = globals()[name if threads > 1 else _SERIAL_TWIN[name]]
        return entry(
            self._arrays,
            *inputs,
            int(x_dim),
            float(sigma),
            float(sigma_y),
            float(rtol),
            reward,
            self._refreshed,
            self._ts,
            self.two_stacks,
            self._split_code,
            threads,
        )
