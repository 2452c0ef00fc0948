"""2-Wasserstein distance between Gaussians vs an independent numpy reference."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchprobe import bures_sq, wasserstein2
from torchprobe.wasserstein import _bures_sq_general, wasserstein2_from_parts

KINDS = ["generic", "near_singular", "anisotropic"]
TOL = {torch.float64: dict(rtol=1e-9, atol=1e-9), torch.float32: dict(rtol=2e-3, atol=2e-3)}


def _pair(rng, random_spd, shape, n, kind1, kind2):
    c1 = random_spd(rng, shape, n, kind1)
    c2 = random_spd(rng, shape, n, kind2)
    m1 = rng.standard_normal(shape + (n,))
    m2 = rng.standard_normal(shape + (n,))
    return m1, c1, m2, c2


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("kind1", KINDS)
@pytest.mark.parametrize("kind2", KINDS)
def test_w2_matches_numpy_reference(rng, random_spd, ref_w2, dtype, n, kind1, kind2):
    m1, c1, m2, c2 = _pair(rng, random_spd, (64,), n, kind1, kind2)
    ref = ref_w2(m1, c1, m2, c2)
    t = [torch.tensor(a, dtype=dtype) for a in (m1, c1, m2, c2)]
    got = wasserstein2(*t)
    assert got.dtype == dtype and got.shape == (64,)
    np.testing.assert_allclose(got.double().numpy(), ref, **TOL[dtype])


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("kind", KINDS)
def test_bures_part_alone_matches_reference(rng, random_spd, ref_w2, n, kind):
    """Equal means: W^2 is the pure Bures term, checked on the squared scale (no sqrt
    amplification of rounding near zero)."""
    c1 = random_spd(rng, (32,), n, kind)
    c2 = random_spd(rng, (32,), n, "generic")
    m = np.zeros((32, n))
    ref_sq = ref_w2(m, c1, m, c2) ** 2
    got = bures_sq(torch.tensor(c1), torch.tensor(c2)).numpy()
    np.testing.assert_allclose(got, ref_sq, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_w2_commuting_covariances_closed_form(rng, n):
    """Diagonal covariances commute: W^2 = |dm|^2 + Σ (sqrt a_i - sqrt b_i)^2 exactly."""
    a = rng.uniform(0.01, 5.0, size=(20, n))
    b = rng.uniform(0.01, 5.0, size=(20, n))
    m1, m2 = rng.standard_normal((20, n)), rng.standard_normal((20, n))
    ref = np.sqrt(((m1 - m2) ** 2).sum(-1) + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum(-1))
    c1 = torch.diag_embed(torch.tensor(a))
    c2 = torch.diag_embed(torch.tensor(b))
    got = wasserstein2(torch.tensor(m1), c1, torch.tensor(m2), c2)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10, atol=1e-10)


def test_w2_rotation_invariance_2d(rng, random_spd):
    """Rotating both Gaussians by the same rotation leaves W unchanged."""
    m1, c1, m2, c2 = _pair(rng, random_spd, (16,), 2, "anisotropic", "generic")
    th = rng.uniform(0, 2 * np.pi, size=16)
    R = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
    Rt = np.swapaxes(R, -1, -2)
    a = wasserstein2(*(torch.tensor(x) for x in (m1, c1, m2, c2)))
    b = wasserstein2(torch.tensor(np.einsum("bij,bj->bi", R, m1)), torch.tensor(R @ c1 @ Rt),
                     torch.tensor(np.einsum("bij,bj->bi", R, m2)), torch.tensor(R @ c2 @ Rt))
    torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_w2_symmetric(rng, random_spd, n):
    m1, c1, m2, c2 = _pair(rng, random_spd, (16,), n, "generic", "anisotropic")
    t = [torch.tensor(a) for a in (m1, c1, m2, c2)]
    torch.testing.assert_close(wasserstein2(t[0], t[1], t[2], t[3]), wasserstein2(t[2], t[3], t[0], t[1]),
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_w2_broadcasting(rng, random_spd, ref_w2, n):
    # (5, 1) against (1, 3) -> (5, 3)
    m1 = rng.standard_normal((5, 1, n))
    c1 = random_spd(rng, (5, 1), n, "generic")
    m2 = rng.standard_normal((1, 3, n))
    c2 = random_spd(rng, (3,), n, "anisotropic")  # (3, n, n) broadcasts as (1, 3, n, n)
    got = wasserstein2(torch.tensor(m1), torch.tensor(c1), torch.tensor(m2), torch.tensor(c2))
    assert got.shape == (5, 3)
    ref = ref_w2(np.broadcast_to(m1, (5, 3, n)), np.broadcast_to(c1, (5, 3, n, n)),
                 np.broadcast_to(m2, (5, 3, n)), np.broadcast_to(c2, (5, 3, n, n)))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_w2_broadcasting_means_with_more_leading_dims(rng, random_spd, ref_w2, n):
    m1 = rng.standard_normal((4, 3, n))
    c1 = random_spd(rng, (), n, "generic")  # (n, n) shared
    m2 = rng.standard_normal((n,))
    c2 = random_spd(rng, (3,), n, "generic")
    got = wasserstein2(torch.tensor(m1), torch.tensor(c1), torch.tensor(m2), torch.tensor(c2))
    assert got.shape == (4, 3)
    ref = ref_w2(m1, np.broadcast_to(c1, (4, 3, n, n)), np.broadcast_to(m2, (4, 3, n)),
                 np.broadcast_to(c2, (4, 3, n, n)))
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("kind", KINDS)
def test_w2_zero_and_finite_gradient_when_coinciding(rng, random_spd, dtype, n, kind):
    c = torch.tensor(random_spd(rng, (8,), n, kind), dtype=dtype)
    m = torch.tensor(rng.standard_normal((8, n)), dtype=dtype)
    m1, m2 = m.clone().requires_grad_(), m.clone().requires_grad_()
    c1, c2 = c.clone().requires_grad_(), c.clone().requires_grad_()
    w = wasserstein2(m1, c1, m2, c2)
    # W = 0 up to rounding, relative to the covariance scale sqrt(tr C)
    scale = torch.diagonal(c, dim1=-2, dim2=-1).sum(-1).sqrt()
    # (W has a sqrt kink at 0, so rounding shows up as ~sqrt(eps) * scale)
    rel = 1e-6 if dtype == torch.float64 else 1e-2
    assert torch.all(w.abs() <= rel * scale), w
    w.sum().backward()
    for g in (m1.grad, m2.grad, c1.grad, c2.grad):
        assert torch.isfinite(g).all()
    # the mean gradient is exactly zero there (subgradient of the kink)
    assert torch.all(m1.grad == 0) and torch.all(m2.grad == 0)
    if kind == "generic":
        # well-conditioned: the covariance (sub)gradient is ~0 as well
        assert c1.grad.abs().max() < (1e-4 if dtype == torch.float64 else 1e-1)


def test_w2_returns_distance_not_square(rng):
    # identical covariances, means 3 apart: W = 3 (W^2 would be 9)
    c = torch.eye(2, dtype=torch.float64) * 0.7
    w = wasserstein2(torch.tensor([0.0, 0.0], dtype=torch.float64), c, torch.tensor([3.0, 0.0], dtype=torch.float64), c)
    assert w.item() == pytest.approx(3.0, abs=1e-12)
    c4 = torch.eye(4, dtype=torch.float64) * 0.7
    w4 = wasserstein2(torch.zeros(4, dtype=torch.float64), c4, torch.tensor([0.0, 0.0, 4.0, 0.0], dtype=torch.float64), c4)
    assert w4.item() == pytest.approx(4.0, abs=1e-7)


def _paper_w2_sq(m1, c1, m2, c2, sqrtm):
    """The paper's printed formula ||m1-m2|| - 2 tr[C1 + C2 + (C1^½ C2 C1^½)^½]."""
    s1 = sqrtm(c1)
    return np.linalg.norm(m1 - m2, axis=-1) - 2 * np.trace(c1 + c2 + sqrtm(s1 @ c2 @ s1), axis1=-2, axis2=-1)


def test_paper_formula_disagrees_with_reference(rng, random_spd, ref_w2, ref_sqrtm):
    # coinciding Gaussians: the correct W^2 is 0, the printed formula is -6 tr C < 0
    c = random_spd(rng, (10,), 2, "generic")
    m = rng.standard_normal((10, 2))
    paper = _paper_w2_sq(m, c, m, c, ref_sqrtm)
    assert np.all(paper < 0)
    np.testing.assert_allclose(paper, -6 * np.trace(c, axis1=-2, axis2=-1), rtol=1e-10)
    lib = wasserstein2(torch.tensor(m), torch.tensor(c), torch.tensor(m), torch.tensor(c)).numpy()
    np.testing.assert_allclose(lib, 0.0, atol=1e-6)
    # random pairs: the printed formula is far from the reference W^2 and the library follows the reference
    m1, c1, m2, c2 = _pair(rng, random_spd, (50,), 2, "generic", "generic")
    ref_sq = ref_w2(m1, c1, m2, c2) ** 2
    paper = _paper_w2_sq(m1, c1, m2, c2, ref_sqrtm)
    assert np.all(np.abs(paper - ref_sq) > 1.0)
    lib_sq = wasserstein2(*(torch.tensor(a) for a in (m1, c1, m2, c2))).numpy() ** 2
    np.testing.assert_allclose(lib_sq, ref_sq, rtol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_bures_closed_form_equals_general_path_2x2(rng, random_spd, ref_w2, kind):
    """Additional to the numpy reference above: both library paths agree on 2x2."""
    c1 = torch.tensor(random_spd(rng, (40,), 2, kind))
    c2 = torch.tensor(random_spd(rng, (40,), 2, "generic"))
    torch.testing.assert_close(bures_sq(c1, c2), _bures_sq_general(c1, c2), rtol=1e-8, atol=1e-10)


def test_from_parts_matches(rng, random_spd):
    m1, c1, m2, c2 = _pair(rng, random_spd, (10,), 2, "generic", "generic")
    t = [torch.tensor(a) for a in (m1, c1, m2, c2)]
    ms = ((t[0] - t[2]) ** 2).sum(-1)
    torch.testing.assert_close(wasserstein2_from_parts(ms, bures_sq(t[1], t[3])), wasserstein2(*t))


# --------------------------------------------------------------------------- gradcheck


def _spd_from_factor(a: torch.Tensor) -> torch.Tensor:
    n = a.shape[-1]
    return a @ a.transpose(-1, -2) + 0.3 * torch.eye(n, dtype=a.dtype)


@pytest.mark.parametrize("n", [2, 4])
def test_w2_gradcheck(n):
    g = torch.Generator().manual_seed(n)
    m1 = torch.randn(3, n, generator=g, dtype=torch.float64).requires_grad_()
    m2 = (torch.randn(3, n, generator=g, dtype=torch.float64) + 2.0).requires_grad_()
    a1 = torch.randn(3, n, n, generator=g, dtype=torch.float64).requires_grad_()
    a2 = torch.randn(3, n, n, generator=g, dtype=torch.float64).requires_grad_()

    def f(m1, a1, m2, a2):
        return wasserstein2(m1, _spd_from_factor(a1), m2, _spd_from_factor(a2))

    assert torch.autograd.gradcheck(f, (m1, a1, m2, a2), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("n", [2, 4])
def test_w2_gradient_matches_finite_difference_of_reference(rng, random_spd, ref_w2, n):
    """Gradient w.r.t. the means against central differences of the numpy reference."""
    m1, c1, m2, c2 = _pair(rng, random_spd, (1,), n, "generic", "anisotropic")
    t1 = torch.tensor(m1, requires_grad=True)
    wasserstein2(t1, torch.tensor(c1), torch.tensor(m2), torch.tensor(c2)).sum().backward()
    h = 1e-6
    fd = np.zeros_like(m1)
    for i in range(n):
        e = np.zeros_like(m1)
        e[0, i] = h
        fd[0, i] = (ref_w2(m1 + e, c1, m2, c2) - ref_w2(m1 - e, c1, m2, c2))[0] / (2 * h)
    np.testing.assert_allclose(t1.grad.numpy(), fd, rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize("bad, match", [
    ([[1.0, 2.0], [0.0, 1.0]], "cov1: not symmetric"),  # bures_sq of this gave 0
    ([[1.0, 2.0], [2.0, 1.0]], "cov1: not positive definite"),  # symmetric, eigenvalues 3 and -1
    ([[-1.0, 0.0], [0.0, 1.0]], "cov1: not positive definite"),
    ([[float("nan"), 0.0], [0.0, 1.0]], "cov1: .*non-finite"),
])
def test_kernels_refuse_covariances_that_are_not_spd(bad, match):
    c = torch.tensor(bad, dtype=torch.float64)
    eye = torch.eye(2, dtype=torch.float64)
    with pytest.raises(ValueError, match=match):
        bures_sq(c, eye)
    with pytest.raises(ValueError, match=match):
        wasserstein2(torch.zeros(2, dtype=torch.float64), c, torch.zeros(2, dtype=torch.float64), eye)


def test_wasserstein_refuses_non_finite_means():
    eye = torch.eye(2)
    with pytest.raises(ValueError, match="mean2: contains NaN"):
        wasserstein2(torch.zeros(2), eye, torch.tensor([0.0, float("nan")]), eye)
