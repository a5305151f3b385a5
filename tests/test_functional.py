"""Tests of ``torchrl_maxconddiv.functional``: ccsd, joint_csd, log_gaussian_kernel.

The float64 references (``tests/reference.py``) are the estimators' plain
formulas (explicit Gram matrices, ``exp`` and Python sums over rows), written
independently of the log-domain implementation under test. The data are scaled
to the kernel widths so that no kernel entry the references need underflows in
float64.
"""

from __future__ import annotations

import itertools
import math
import zlib

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import ccsd_reference as _ref_ccsd_2d
from reference import joint_csd_reference as _ref_joint_2d

from torchrl_maxconddiv.functional import ccsd, joint_csd, log_gaussian_kernel

SETTINGS = settings(max_examples=40, deadline=None)
DTYPES = (torch.float32, torch.float64)
# float32 results are compared with the float64 reference on the same
# float32-rounded inputs.
RTOL = {torch.float32: 2e-3, torch.float64: 1e-6}


# ---------------------------------------------------------------------------
# Independent float64 references
# ---------------------------------------------------------------------------


def _reference(ref_2d, xf, yf, xc, yc, sigma, sigma_y=None):
    """Apply a 2-D reference item by item over the broadcast batch dimensions."""
    sigma_y = sigma if sigma_y is None else sigma_y
    arrays = [t.detach().to(torch.float64).numpy() for t in (xf, yf, xc, yc)]
    batch = np.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    arrays = [np.broadcast_to(a, batch + a.shape[-2:]) for a in arrays]
    out = np.empty(batch)
    for idx in np.ndindex(*batch):
        out[idx] = ref_2d(*(a[idx] for a in arrays), sigma, sigma_y)
    return torch.from_numpy(out)


# ---------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------


def _seed(*params) -> int:
    """A stable seed per parameter combination (``hash`` is salted per process)."""
    return zlib.crc32(repr(params).encode())


def _halves(gen, batch, n_f, n_c, d_x, d_y, dtype, sigma=1.0, sigma_y=None):
    """Former and current samples whose conditionals differ: D is clearly nonzero.

    Spreads are comparable to the kernel widths; the current half is shifted by
    0.5 sigma in x and its y depends on x differently (opposite slope, offset by
    2 sigma_y), so even single samples have y_f and y_c about 1 to 3 sigma_y apart.
    """
    sigma_y = sigma if sigma_y is None else sigma_y

    def randn(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    xf = sigma * randn(*batch, n_f, d_x)
    xc = sigma * (randn(*batch, n_c, d_x) + 0.5)
    yf = 0.15 * randn(*batch, n_f, d_y) + 0.5 * torch.tanh(xf[..., :1] / sigma)
    yc = 0.15 * randn(*batch, n_c, d_y) - 0.5 * torch.tanh(xc[..., :1] / sigma) + 2
    yf, yc = sigma_y * yf, sigma_y * yc
    return tuple(t.to(dtype) for t in (xf, yf, xc, yc))


@st.composite
def _problems(draw, dtypes=DTYPES):
    """A random (x_f, y_f, x_c, y_c, sigma, sigma_y) in units of the kernel widths."""
    dtype = draw(st.sampled_from(dtypes))
    batch = tuple(draw(st.lists(st.integers(1, 3), max_size=2)))
    n_f, n_c = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    d_x, d_y = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    sigma = draw(st.floats(0.1, 10.0))
    sigma_y = draw(st.none() | st.floats(0.1, 10.0))
    scale = draw(st.floats(0.05, 5.0))  # data spread, in kernel widths
    gen = torch.Generator().manual_seed(draw(st.integers(0, 2**32 - 1)))
    s_y = sigma if sigma_y is None else sigma_y

    def sample(n, d, width):
        loc = torch.randn(d, generator=gen, dtype=torch.float64)
        pts = loc + scale * torch.randn(
            *batch, n, d, generator=gen, dtype=torch.float64
        )
        if draw(st.booleans()):  # repeated samples are a legitimate edge case
            pts[..., n // 2 :, :] = pts[..., :1, :]
        return (width * pts).to(dtype)

    xf, xc = sample(n_f, d_x, sigma), sample(n_c, d_x, sigma)
    yf, yc = sample(n_f, d_y, s_y), sample(n_c, d_y, s_y)
    return xf, yf, xc, yc, sigma, sigma_y


def _shifted(problem, shift):
    """The problem with its current half moved ``shift`` kernel widths away."""
    xf, yf, xc, yc, sigma, sigma_y = problem
    s_y = sigma if sigma_y is None else sigma_y
    return xf, yf, xc + shift * sigma, yc + shift * s_y, sigma, sigma_y


# Reference grid, shared by ccsd and joint_csd.
BATCHES = [(), (3,), (2, 3)]
SIZES = [(1, 1), (1, 4), (5, 5), (7, 3)]  # (n_former, n_current)
DIMS = [(1, 1), (3, 2)]  # (d_x, d_y)
SIGMAS = [(1.0, None), (0.6, 1.4), (2.5, 0.5)]  # (sigma, sigma_y)
GRID = list(itertools.product(BATCHES, SIZES, DIMS, SIGMAS, DTYPES))


def _grid_ids(case):
    batch, (n_f, n_c), (d_x, d_y), (s, s_y), dtype = case
    return f"b{batch}-n{n_f},{n_c}-d{d_x},{d_y}-s{s},{s_y}-{str(dtype)[6:]}"


def _check_against_reference(fn, ref_2d, case):
    batch, (n_f, n_c), (d_x, d_y), (sigma, sigma_y), dtype = case
    gen = torch.Generator().manual_seed(_seed(fn.__name__, case))
    xf, yf, xc, yc = _halves(gen, batch, n_f, n_c, d_x, d_y, dtype, sigma, sigma_y)
    expected = _reference(ref_2d, xf, yf, xc, yc, sigma, sigma_y)
    assert expected.abs().min() > 0.05, "test data too close to D = 0"
    got = fn(xf, yf, xc, yc, sigma, sigma_y=sigma_y)
    assert got.shape == batch
    assert got.dtype == dtype
    torch.testing.assert_close(got.double(), expected, rtol=RTOL[dtype], atol=0)


# ---------------------------------------------------------------------------
# Input validation, shared by ccsd and joint_csd
# ---------------------------------------------------------------------------

ARG_NAMES = ("x_former", "y_former", "x_current", "y_current")


def _valid_args():
    gen = torch.Generator().manual_seed(7)
    return _halves(gen, (), 4, 3, 2, 1, torch.float64)


def _with(args, name, value):
    args = list(args)
    args[ARG_NAMES.index(name)] = value
    return args


class _ValidationTests:
    """Mixed into each estimator's test class; ``fn`` is the estimator."""

    fn = staticmethod(ccsd)

    @pytest.mark.parametrize("sigma", [0.0, -1.0, math.nan, math.inf, -math.inf])
    def test_bad_sigma_raises(self, sigma):
        with pytest.raises(ValueError, match=r"^sigma must"):
            self.fn(*_valid_args(), sigma)
        with pytest.raises(ValueError, match=r"^sigma must"):
            self.fn(*_valid_args(), sigma, sigma_y=1.0)

    @pytest.mark.parametrize("sigma_y", [0.0, -0.5, math.nan, math.inf])
    def test_bad_sigma_y_raises(self, sigma_y):
        with pytest.raises(ValueError, match=r"^sigma_y must"):
            self.fn(*_valid_args(), 1.0, sigma_y=sigma_y)

    @pytest.mark.parametrize("name", ARG_NAMES)
    @pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool])
    def test_integer_dtype_raises(self, name, dtype):
        args = _valid_args()
        bad = args[ARG_NAMES.index(name)].round().to(dtype)
        with pytest.raises(TypeError, match=name):
            self.fn(*_with(args, name, bad))

    @pytest.mark.parametrize("half", ["former", "current"])
    def test_mismatched_sample_counts_raise(self, half):
        args = _valid_args()
        y = args[ARG_NAMES.index(f"y_{half}")]
        with pytest.raises(ValueError, match=f"x_{half} and y_{half}"):
            self.fn(*_with(args, f"y_{half}", y[:-1]))

    @pytest.mark.parametrize("var", ["x", "y"])
    def test_mismatched_feature_dims_raise(self, var):
        args = _valid_args()
        cur = args[ARG_NAMES.index(f"{var}_current")]
        wider = torch.cat([cur, cur[..., :1]], dim=-1)
        with pytest.raises(ValueError, match=f"{var}_former and {var}_current"):
            self.fn(*_with(args, f"{var}_current", wider))

    @pytest.mark.parametrize("name", ARG_NAMES)
    def test_one_dimensional_input_raises(self, name):
        args = _valid_args()
        flat = args[ARG_NAMES.index(name)][..., 0]
        with pytest.raises(ValueError, match=name):
            self.fn(*_with(args, name, flat))

    @pytest.mark.parametrize("name", ARG_NAMES)
    def test_empty_half_raises(self, name):
        args = _valid_args()
        empty = args[ARG_NAMES.index(name)][:0]
        with pytest.raises(ValueError, match=name):
            self.fn(*_with(args, name, empty))


def _check_batch_consistency(fn, dtype, rtol):
    gen = torch.Generator().manual_seed(_seed(fn.__name__, "batch", dtype))
    xf, yf, xc, yc = _halves(gen, (3, 4), 6, 5, 3, 2, dtype, 0.8, 1.3)
    batched = fn(xf, yf, xc, yc, 0.8, sigma_y=1.3)
    assert batched.shape == (3, 4)
    looped = torch.stack(
        [
            torch.stack(
                [
                    fn(xf[a, b], yf[a, b], xc[a, b], yc[a, b], 0.8, sigma_y=1.3)
                    for b in range(4)
                ]
            )
            for a in range(3)
        ]
    )
    torch.testing.assert_close(batched, looped, rtol=rtol, atol=0)


def _check_broadcasting(fn):
    """Leading dims broadcast between the four inputs, as the module promises."""
    gen = torch.Generator().manual_seed(_seed(fn.__name__, "broadcast"))
    xf, yf, xc, yc = _halves(gen, (), 5, 4, 2, 2, torch.float64)
    xf = xf + 0.1 * torch.randn(3, 1, 5, 2, generator=gen, dtype=torch.float64)
    yc = yc + 0.1 * torch.randn(4, 4, 2, generator=gen, dtype=torch.float64)
    got = fn(xf, yf, xc, yc, 1.1)
    assert got.shape == (3, 4)
    full = [t.expand(3, 4, *t.shape[-2:]) for t in (xf, yf, xc, yc)]
    torch.testing.assert_close(got, fn(*full, 1.1), rtol=1e-12, atol=0)
    torch.testing.assert_close(
        got, _reference(_REFS[fn], *full, 1.1), rtol=1e-6, atol=0
    )


_REFS = {ccsd: _ref_ccsd_2d, joint_csd: _ref_joint_2d}


# ---------------------------------------------------------------------------
# ccsd
# ---------------------------------------------------------------------------


class TestCCSD(_ValidationTests):
    fn = staticmethod(ccsd)

    @pytest.mark.parametrize("case", GRID, ids=_grid_ids)
    def test_matches_float64_reference(self, case):
        _check_against_reference(ccsd, _ref_ccsd_2d, case)

    def test_single_samples_closed_form(self):
        # n_f = n_c = 1: S_f = S_c = 1 and X_fc = X_cf = L_fc, so
        # D = -2 log L_fc = ||y_f - y_c||^2 / sigma_y^2 whatever x is.
        xf, xc = torch.tensor([[0.3, -1.0]]), torch.tensor([[2.0, 0.5]])
        yf, yc = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, 0.5]])
        got = ccsd(xf.double(), yf.double(), xc.double(), yc.double(), 0.7, sigma_y=1.5)
        assert got.item() == pytest.approx((1.0 + 2.25) / 1.5**2, rel=1e-12)

    def test_docstring_example(self):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2, 8, 3, generator=g)
        y = torch.randn(2, 8, 2, generator=g)
        assert ccsd(x[:, :4], y[:, :4], x[:, 4:], y[:, 4:]).shape == (2,)
        assert torch.equal(ccsd(x, y, x, y), torch.zeros(2))

    def test_sigma_y_defaults_to_sigma(self):
        gen = torch.Generator().manual_seed(11)
        args = _halves(gen, (2,), 5, 6, 2, 3, torch.float64)
        torch.testing.assert_close(
            ccsd(*args, 1.7), ccsd(*args, 1.7, sigma_y=1.7), rtol=0, atol=0
        )
        assert not torch.allclose(ccsd(*args, 1.7), ccsd(*args, 1.7, sigma_y=0.9))

    def test_mixed_dtypes_promote(self):
        gen = torch.Generator().manual_seed(12)
        xf, yf, xc, yc = _halves(gen, (), 5, 6, 2, 3, torch.float64)
        got = ccsd(xf.float(), yf, xc, yc.float(), 1.0)
        assert got.dtype == torch.float64

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_batch_matches_per_item_loop(self, dtype):
        _check_batch_consistency(
            ccsd, dtype, rtol=1e-5 if dtype == torch.float32 else 1e-12
        )

    def test_leading_dims_broadcast(self):
        _check_broadcasting(ccsd)

    @SETTINGS
    @given(_problems())
    def test_zero_for_identical_halves(self, problem):
        xf, yf, _, _, sigma, sigma_y = problem
        assert torch.all(ccsd(xf, yf, xf, yf, sigma, sigma_y=sigma_y) == 0.0)
        # Equal values in distinct tensors, too.
        got = ccsd(xf, yf, xf.clone(), yf.clone(), sigma, sigma_y=sigma_y)
        assert torch.all(got == 0.0)

    @SETTINGS
    @given(_problems(dtypes=(torch.float64,)))
    def test_symmetric_in_former_and_current(self, problem):
        xf, yf, xc, yc, sigma, sigma_y = problem
        forward = ccsd(xf, yf, xc, yc, sigma, sigma_y=sigma_y)
        backward = ccsd(xc, yc, xf, yf, sigma, sigma_y=sigma_y)
        torch.testing.assert_close(forward, backward, rtol=1e-10, atol=1e-12)

    @SETTINGS
    @given(_problems(dtypes=(torch.float64,)), st.integers(0, 2**32 - 1))
    def test_invariant_to_permutations_within_a_half(self, problem, seed):
        xf, yf, xc, yc, sigma, sigma_y = problem
        gen = torch.Generator().manual_seed(seed)
        pf = torch.randperm(xf.shape[-2], generator=gen)
        pc = torch.randperm(xc.shape[-2], generator=gen)
        base = ccsd(xf, yf, xc, yc, sigma, sigma_y=sigma_y)
        permuted = ccsd(
            xf[..., pf, :],
            yf[..., pf, :],
            xc[..., pc, :],
            yc[..., pc, :],
            sigma,
            sigma_y=sigma_y,
        )
        torch.testing.assert_close(permuted, base, rtol=1e-10, atol=1e-12)

    @SETTINGS
    @given(_problems(), st.floats(0.0, 60.0))
    def test_finite_for_finite_inputs(self, problem, shift):
        got = ccsd(*_shifted(problem, shift)[:4], problem[4], sigma_y=problem[5])
        assert torch.isfinite(got).all(), got

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_finite_and_large_for_halves_50_sigma_apart(self, dtype):
        gen = torch.Generator().manual_seed(_seed("ccsd-far", dtype))
        sigma, sigma_y = 0.7, 1.3
        xf, yf, xc, yc = _halves(gen, (2,), 6, 5, 2, 2, torch.float64, sigma, sigma_y)
        xc, yc = xc + 50 * sigma, yc + 50 * sigma_y
        # Every cross kernel underflows, even in float64.
        assert not (torch.cdist(xf, xc) ** 2 / (2 * sigma**2) < 745).any()
        xf, yf, xc, yc = (t.to(dtype) for t in (xf, yf, xc, yc))
        got = ccsd(xf, yf, xc, yc, sigma, sigma_y=sigma_y)
        assert torch.isfinite(got).all(), got
        assert (got > 1000).all(), got
        # Moving x alone apart leaves p(y | x) comparable: finite, moderate.
        got_x = ccsd(xf, yf, xc, yc - 50 * sigma_y, sigma, sigma_y=sigma_y)
        assert torch.isfinite(got_x).all(), got_x
        assert (got_x.abs() < 100).all(), got_x


# ---------------------------------------------------------------------------
# joint_csd
# ---------------------------------------------------------------------------


class TestJointCSD(_ValidationTests):
    fn = staticmethod(joint_csd)

    @pytest.mark.parametrize("case", GRID, ids=_grid_ids)
    def test_matches_float64_reference(self, case):
        _check_against_reference(joint_csd, _ref_joint_2d, case)

    def test_docstring_example(self):
        g = torch.Generator().manual_seed(0)
        x, y = torch.randn(6, 3, generator=g), torch.randn(6, 2, generator=g)
        assert joint_csd(x[:3], y[:3], x[3:], y[3:]) > 0
        assert joint_csd(x, y, x, y).item() == 0.0

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_batch_matches_per_item_loop(self, dtype):
        _check_batch_consistency(
            joint_csd, dtype, rtol=1e-5 if dtype == torch.float32 else 1e-12
        )

    def test_leading_dims_broadcast(self):
        _check_broadcasting(joint_csd)

    @SETTINGS
    @given(_problems())
    def test_zero_for_identical_halves(self, problem):
        xf, yf, _, _, sigma, sigma_y = problem
        assert torch.all(joint_csd(xf, yf, xf, yf, sigma, sigma_y=sigma_y) == 0.0)
        got = joint_csd(xf, yf, xf.clone(), yf.clone(), sigma, sigma_y=sigma_y)
        assert torch.all(got == 0.0)

    @SETTINGS
    @given(_problems(dtypes=(torch.float64,)))
    def test_symmetric_in_former_and_current(self, problem):
        xf, yf, xc, yc, sigma, sigma_y = problem
        forward = joint_csd(xf, yf, xc, yc, sigma, sigma_y=sigma_y)
        backward = joint_csd(xc, yc, xf, yf, sigma, sigma_y=sigma_y)
        torch.testing.assert_close(forward, backward, rtol=1e-10, atol=1e-12)

    @SETTINGS
    @given(_problems(), st.floats(0.0, 60.0))
    def test_finite_for_finite_inputs(self, problem, shift):
        got = joint_csd(*_shifted(problem, shift)[:4], problem[4], sigma_y=problem[5])
        assert torch.isfinite(got).all(), got

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_finite_and_large_for_halves_50_sigma_apart(self, dtype):
        gen = torch.Generator().manual_seed(_seed("joint-far", dtype))
        sigma, sigma_y = 0.7, 1.3
        xf, yf, xc, yc = _halves(gen, (2,), 6, 5, 2, 2, dtype, sigma, sigma_y)
        got = joint_csd(
            xf, yf, xc + 50 * sigma, yc + 50 * sigma_y, sigma, sigma_y=sigma_y
        )
        assert torch.isfinite(got).all(), got
        assert (got > 1000).all(), got


# ---------------------------------------------------------------------------
# log_gaussian_kernel
# ---------------------------------------------------------------------------


def _ref_log_kernel(a: torch.Tensor, b: torch.Tensor, sigma: float) -> torch.Tensor:
    a64, b64 = a.to(torch.float64).numpy(), b.to(torch.float64).numpy()
    batch = np.broadcast_shapes(a64.shape[:-2], b64.shape[:-2])
    a64 = np.broadcast_to(a64, batch + a64.shape[-2:])
    b64 = np.broadcast_to(b64, batch + b64.shape[-2:])
    out = np.empty(batch + (a64.shape[-2], b64.shape[-2]))
    for idx in np.ndindex(*batch):
        for j, i in np.ndindex(*out.shape[-2:]):
            diff = a64[idx][j] - b64[idx][i]
            out[idx + (j, i)] = -np.sum(diff * diff) / (2.0 * sigma**2)
    return torch.from_numpy(out)


class TestLogGaussianKernel:
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("sigma", [0.3, 1.0, 4.0])
    @pytest.mark.parametrize(
        ("a_shape", "b_shape"),
        [
            ((1, 1), (1, 1)),
            ((4, 3), (6, 3)),
            ((2, 5, 2), (2, 3, 2)),
            ((2, 1, 4, 1), (3, 2, 1)),  # batch dims broadcast to (2, 3)
        ],
    )
    def test_matches_float64_formula(self, a_shape, b_shape, sigma, dtype):
        gen = torch.Generator().manual_seed(_seed(a_shape, b_shape, sigma, dtype))
        a = (sigma * torch.randn(*a_shape, generator=gen, dtype=torch.float64)).to(
            dtype
        )
        b = sigma * torch.randn(*b_shape, generator=gen, dtype=torch.float64) + 0.3
        b = b.to(dtype)
        got = log_gaussian_kernel(a, b, sigma)
        expected = _ref_log_kernel(a, b, sigma)
        assert got.shape == expected.shape
        assert got.dtype == dtype
        assert (expected < 0).all()  # no coincident points, no trivial zeros
        rtol = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(got.double(), expected, rtol=rtol, atol=0)

    def test_no_cancellation_far_from_origin(self):
        # Points 1e4 from the origin, 0.1 apart: the |a|^2 + |b|^2 - 2ab expansion
        # would lose every digit in float32.
        gen = torch.Generator().manual_seed(3)
        a = (1e4 + 0.1 * torch.randn(5, 3, generator=gen)).float()
        b = (1e4 + 0.1 * torch.randn(4, 3, generator=gen)).float()
        expected = _ref_log_kernel(a, b, 0.1)
        got = log_gaussian_kernel(a, b, 0.1)
        torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=0)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_self_gram_is_exactly_symmetric_with_zero_diagonal(self, dtype):
        # ccsd's exact zero for identical halves relies on this.
        gen = torch.Generator().manual_seed(4)
        a = (3.0 * torch.randn(2, 9, 4, generator=gen) + 5.0).to(dtype)
        got = log_gaussian_kernel(a, a, 1.3)
        assert torch.equal(got, got.mT)
        assert torch.all(got.diagonal(dim1=-2, dim2=-1) == 0.0)

    def test_hand_computed_values(self):
        a = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
        expected = torch.tensor([[0.0, -12.5], [-12.5, 0.0]])
        torch.testing.assert_close(log_gaussian_kernel(a, a, sigma=1.0), expected)
        b = torch.tensor([[0.0, 1.0]])  # the docstring's example
        expected = torch.tensor([[-0.5], [-9.0]])
        torch.testing.assert_close(log_gaussian_kernel(a, b, sigma=1.0), expected)
        torch.testing.assert_close(log_gaussian_kernel(a, b, sigma=2.0), expected / 4)


@pytest.mark.parametrize("fn", [ccsd, joint_csd], ids=["ccsd", "joint_csd"])
@pytest.mark.parametrize(
    "dtype, shift", [(torch.float32, 1.9e19), (torch.float64, 1.4e154)]
)
def test_finite_where_squared_distances_overflow(fn, dtype, shift):
    # |shift|^2 overflows the dtype: the log-kernel is floored, not -inf.
    gen = torch.Generator().manual_seed(_seed("overflow", dtype))
    xf, yf, xc, yc = _halves(gen, (2,), 4, 3, 2, 2, dtype)
    got = fn(xf, yf, xc + shift, yc + shift)
    assert torch.isfinite(got).all() and (got > 0).all(), got
    assert (fn(xf, yf, xf.clone(), yf.clone()) == 0).all()
