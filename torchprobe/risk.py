"""Mode risk (DESIGN.md item 4) and the ego's own uncertainty model.

    r^i_k(t) = p^i_k (1 + exp(-α W(P^e(t), P^i_k(t)))),   r in (p_k, 2 p_k].

W is the 2-Wasserstein distance (not squared) between the ego's Gaussian
N(x^e(t), C^e(t)) and mode k's Gaussian. The paper leaves α and C^e(t) open;
defaults are in :class:`torchprobe.config.RiskConfig`.
"""
from __future__ import annotations

import torch

from .wasserstein import bures_sq, safe_sqrt

Tensor = torch.Tensor


def ego_covariance(horizon: int, dt: float, sigma0: float, growth: float, *, dtype=None, device=None) -> Tensor:
    """Isotropic ego position covariance C^e(t) for t = 1..T.

    Variance sigma0^2 + (growth * t * dt)^2: a tracking error that starts at
    sigma0 [m] and grows linearly in standard deviation at ``growth`` [m/s].

    Returns:
        (T, 2, 2)
    """
    t = torch.arange(1, horizon + 1, dtype=dtype or torch.get_default_dtype(), device=device) * dt
    var = sigma0**2 + (growth * t) ** 2
    eye = torch.eye(2, dtype=var.dtype, device=device)
    return var[:, None, None] * eye


def mode_bures_sq(ego_cov: Tensor, covs: Tensor) -> Tensor:
    """Squared Bures term between ego and mode covariances, independent of the plan.

    Args:
        ego_cov: (T, 2, 2) or (B, T, 2, 2).
        covs: (B, N, K, T, 2, 2).
    Returns:
        (B, N, K, T)
    """
    if ego_cov.dim() == 4:
        ego_cov = ego_cov[:, None, None]
    return bures_sq(ego_cov, covs, validate=False)  # the planner validated the prediction


def mode_risk(ego_pos: Tensor, means: Tensor, probs: Tensor, bures2: Tensor, alpha: float) -> Tensor:
    """Risk of each agent's mode at each step.

    Args:
        ego_pos: (B, T, 2) ego positions at t = 1..T (the plan or the reference).
        means: (B, N, K, T, 2) mode means.
        probs: (B, N, K) mode probabilities.
        bures2: (B, N, K, T) from :func:`mode_bures_sq`.
        alpha: sensitivity [1/m].
    Returns:
        r: (B, N, K, T)
    """
    d2 = ((ego_pos[:, None, None] - means) ** 2).sum(-1)
    w = safe_sqrt(d2 + bures2)
    return probs[..., None] * (1.0 + torch.exp(-alpha * w))
