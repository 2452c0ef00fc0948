"""Shared fixtures and independent numpy float64 references.

The references here are written from the math (DESIGN.md), not from the library
code: matrix square roots by eigendecomposition, densities written out, etc.
They are exposed as fixtures so that test modules do not import conftest.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

# One thread per test process (and per process a test starts): the suite runs one
# process per core (scripts/test.sh, pytest-xdist), and two threads per process on a
# loaded 2-core machine ran many times slower than one.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)


# --------------------------------------------------------------------------- numpy references


def np_sqrtm_psd(c: np.ndarray) -> np.ndarray:
    """Symmetric PSD matrix square root by eigendecomposition, batched over leading dims."""
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    w, v = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    return (v * np.sqrt(w)[..., None, :]) @ np.swapaxes(v, -1, -2)


def np_w2(m1, c1, m2, c2) -> np.ndarray:
    """2-Wasserstein distance W (not squared) between Gaussians, numpy float64.

    W^2 = |m1-m2|^2 + tr C1 + tr C2 - 2 tr((C1^½ C2 C1^½)^½)
    """
    m1, c1, m2, c2 = (np.asarray(a, dtype=np.float64) for a in (m1, c1, m2, c2))
    s1 = np_sqrtm_psd(c1)
    mid = s1 @ c2 @ s1
    cross = np.trace(np_sqrtm_psd(mid), axis1=-2, axis2=-1)
    w2sq = ((m1 - m2) ** 2).sum(-1) + np.trace(c1, axis1=-2, axis2=-1) + np.trace(c2, axis1=-2, axis2=-1) - 2 * cross
    return np.sqrt(np.clip(w2sq, 0.0, None))


def np_random_spd(rng: np.random.Generator, shape: tuple, n: int, kind: str = "generic") -> np.ndarray:
    """Random SPD matrices (*shape, n, n).

    kind: "generic" (eigenvalues in [0.2, 3]), "near_singular" (eigenvalue ratio 1e-6),
    "anisotropic" (eigenvalue ratio ~1e4, random rotation).
    """
    q, _ = np.linalg.qr(rng.standard_normal(shape + (n, n)))
    if kind == "generic":
        ev = rng.uniform(0.2, 3.0, size=shape + (n,))
    elif kind == "near_singular":
        # largest eigenvalue O(1), all others 1e-6 of it (ratio 1e-6)
        top = rng.uniform(0.5, 2.0, size=shape + (1,))
        small = top * 1e-6 * rng.uniform(1.0, 1.5, size=shape + (n - 1,))
        ev = np.concatenate([top, small], axis=-1)
    elif kind == "anisotropic":
        ev = np.exp(rng.uniform(np.log(1e-2), np.log(1e2), size=shape + (n,)))
        ev[..., 0] = 1e2
        ev[..., -1] = 1e-2
    else:
        raise ValueError(kind)
    c = (q * ev[..., None, :]) @ np.swapaxes(q, -1, -2)
    return 0.5 * (c + np.swapaxes(c, -1, -2))


def np_gauss_logpdf_2d(x, mean, cov) -> np.ndarray:
    """log N(x; mean, cov) in 2-D using np.linalg.inv / det."""
    x, mean, cov = (np.asarray(a, dtype=np.float64) for a in (x, mean, cov))
    d = x - mean
    inv = np.linalg.inv(cov)
    maha = np.einsum("...i,...ij,...j->...", d, inv, d)
    return -0.5 * maha - 0.5 * np.log(np.linalg.det(cov)) - np.log(2 * np.pi)


def np_softplus(x):
    x = np.asarray(x, dtype=np.float64)
    return np.logaddexp(0.0, x)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def ref_w2():
    return np_w2


@pytest.fixture
def ref_sqrtm():
    return np_sqrtm_psd


@pytest.fixture
def random_spd():
    return np_random_spd


@pytest.fixture
def ref_gauss_logpdf_2d():
    return np_gauss_logpdf_2d


@pytest.fixture
def ref_softplus():
    return np_softplus


@pytest.fixture(autouse=True)
def _torch_seed():
    torch.manual_seed(0)
    yield
