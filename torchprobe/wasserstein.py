"""2-Wasserstein distance between Gaussians (DESIGN.md item 3).

    W2^2 = |m1 - m2|^2 + tr C1 + tr C2 - 2 tr((C1^½ C2 C1^½)^½)

The paper prints a different formula (a sign, a missing square and a misplaced
trace); this is the correct one. The covariance part, the squared Bures
distance, does not depend on the means, so the planner computes it once per
replanning step with :func:`bures_sq` and adds the mean part in its inner loop.
"""
from __future__ import annotations

import torch

from .types import check_spd

Tensor = torch.Tensor


def safe_sqrt(x: Tensor, eps: float = 0.0) -> Tensor:
    """sqrt(max(x, 0)) with a zero (sub)gradient instead of Inf/NaN at x <= eps.

    Used where the argument can be exactly zero (W at coinciding Gaussians, a
    distance at zero separation): the true function has a kink there.
    """
    pos = x > eps
    # x * 0 rather than zeros: a NaN argument must stay NaN so that the planner's
    # fallback sees it, instead of being silently mapped to a distance of 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), x * 0.0)


def _bures_sq_2x2(cov1: Tensor, cov2: Tensor) -> Tensor:
    # For 2x2 SPD: tr((C1^½ C2 C1^½)^½) = sqrt(tr(C1 C2) + 2 sqrt(det C1 det C2)),
    # since a 2x2 SPD matrix A has (tr A^½)^2 = tr A + 2 sqrt(det A).
    a1, b1, c1, d1 = cov1[..., 0, 0], cov1[..., 0, 1], cov1[..., 1, 0], cov1[..., 1, 1]
    a2, b2, c2, d2 = cov2[..., 0, 0], cov2[..., 0, 1], cov2[..., 1, 0], cov2[..., 1, 1]
    tr12 = a1 * a2 + b1 * c2 + c1 * b2 + d1 * d2
    det1 = a1 * d1 - b1 * c1
    det2 = a2 * d2 - b2 * c2
    cross = torch.sqrt(tr12 + 2.0 * torch.sqrt(det1 * det2))
    return (a1 + d1 + a2 + d2 - 2.0 * cross).clamp_min(0.0)


def _bures_sq_general(cov1: Tensor, cov2: Tensor) -> Tensor:
    # C1 = L L^T; L^T C2 L is similar to C1 C2 and hence to C1^½ C2 C1^½, so the
    # trace of the square root is the sum of sqrt eigenvalues of a symmetric
    # matrix: no matrix square root, and eigvalsh's gradient of a spectral sum is
    # well defined even for repeated eigenvalues.
    L = torch.linalg.cholesky(cov1)
    mid = L.transpose(-1, -2) @ cov2 @ L
    mid = 0.5 * (mid + mid.transpose(-1, -2))
    ev = torch.linalg.eigvalsh(mid).clamp_min(0.0)
    cross = torch.sqrt(ev).sum(-1)
    tr = torch.diagonal(cov1, dim1=-2, dim2=-1).sum(-1) + torch.diagonal(cov2, dim1=-2, dim2=-1).sum(-1)
    return (tr - 2.0 * cross).clamp_min(0.0)


def bures_sq(cov1: Tensor, cov2: Tensor, validate: bool = True) -> Tensor:
    """Squared Bures distance ``tr C1 + tr C2 - 2 tr((C1^½ C2 C1^½)^½)``.

    Args:
        cov1, cov2: (..., n, n) SPD, broadcastable. n = 2 uses a closed form,
            other n a Cholesky + symmetric eigenvalue path.
        validate: raise ``ValueError`` unless both are finite, symmetric and
            positive definite (on a non-SPD input the formula returns finite
            garbage, e.g. 0 for a non-symmetric one). Off in the planner's
            inner loop, whose inputs were validated once.
    Returns:
        (...,) non-negative.
    """
    if validate:
        _check_covs(cov1, cov2)
    if cov1.shape[-1] == 2 and cov2.shape[-1] == 2:
        return _bures_sq_2x2(cov1, cov2)
    cov1, cov2 = torch.broadcast_tensors(cov1, cov2)
    return _bures_sq_general(cov1, cov2)


def wasserstein2(mean1: Tensor, cov1: Tensor, mean2: Tensor, cov2: Tensor, validate: bool = True) -> Tensor:
    """2-Wasserstein distance W (not W^2) between N(mean1, cov1) and N(mean2, cov2).

    Args:
        mean1, mean2: (..., n), broadcastable.
        cov1, cov2: (..., n, n) SPD, broadcastable with the means.
        validate: raise ``ValueError`` unless the means are finite and the
            covariances SPD (see :func:`bures_sq`).
    Returns:
        W: (...,) in the units of the means. Its gradient is finite (zero) where
        the two Gaussians coincide.
    """
    if validate:
        for name, m in (("mean1", mean1), ("mean2", mean2)):
            if not m.is_floating_point():
                raise ValueError(f"{name}: expected a floating-point tensor, got dtype {m.dtype}")
            if not bool(torch.isfinite(m).all()):
                raise ValueError(f"{name}: contains NaN or Inf")
        _check_covs(cov1, cov2)
    d2 = ((mean1 - mean2) ** 2).sum(-1)
    return safe_sqrt(d2 + bures_sq(cov1, cov2, validate=False))


def _check_covs(cov1: Tensor, cov2: Tensor) -> None:
    for name, c in (("cov1", cov1), ("cov2", cov2)):
        if not c.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point tensor, got dtype {c.dtype}")
        if c.dim() < 2 or c.shape[-1] != c.shape[-2]:
            raise ValueError(f"{name}: expected (..., n, n) matrices, got shape {tuple(c.shape)}")
        check_spd(name, c.detach())


def wasserstein2_from_parts(mean_sq: Tensor, bures2: Tensor) -> Tensor:
    """W from a precomputed squared mean distance (...,) and squared Bures term (...,)."""
    return safe_sqrt(mean_sq + bures2)
