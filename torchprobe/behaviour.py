"""Agent reward model from the ego's view and the modified Boltzmann likelihood
(DESIGN.md items 6-7).

    R^i_k(φ) = Σ_t φᵀ [-|v_k(t) - v̄|, d_sat(|μ_k(t) - x^e(t)|), -|μ_k(t) - x̄^i(t)|]
    log p̂_k(φ) = log_softmax_k(log p_k + λ R_k(φ))

Departures from the paper, each for a reason:
- the third feature is a penalty (the paper's plus sign would reward leaving one's lane);
- the distance feature is saturated smoothly, d_sat(d) = d_max tanh(d / d_max),
  because a raw distance is unbounded and swamps the other two terms;
- λ (rationality) scales R, which sums over T steps and would saturate exp(R).

R is linear in φ, so for M particles the likelihood is one (M, D) @ (D, K)
product per agent; and only the distance feature depends on the ego plan, so
the planner precomputes the rest once per replanning step.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor

#: Number of behaviour features (D): speed tracking, distance to ego, lane keeping.
NUM_FEATURES = 3
#: Index of the only feature that depends on the ego's plan.
DISTANCE_FEATURE = 1


def saturate(d: Tensor, d_max: float) -> Tensor:
    """Smooth cap d_max * tanh(d / d_max): ~d for small d, -> d_max for large d."""
    return d_max * torch.tanh(d / d_max)


def mode_speeds(means: Tensor, dt: float) -> Tensor:
    """Speeds along each mode's mean path by finite differences.

    means: (..., T, 2) -> (..., T); the first step repeats the second's difference
    (a mean path carries no information about the speed before it starts).
    """
    if means.shape[-2] < 2:
        return torch.zeros(means.shape[:-1], dtype=means.dtype, device=means.device)
    step = torch.linalg.vector_norm(means[..., 1:, :] - means[..., :-1, :], dim=-1) / dt
    return torch.cat([step[..., :1], step], dim=-1)


def mode_distances(means: Tensor, ego_pos: Tensor) -> Tensor:
    """|μ_k(t) - x^e(t)| per step. means: (B, N, K, T, 2), ego_pos: (B, T, 2) -> (B, N, K, T)"""
    diff = means - ego_pos[:, None, None]
    # +tiny keeps the norm's gradient finite at zero separation
    return torch.sqrt((diff * diff).sum(-1) + 1e-12)


def distance_feature(means: Tensor, ego_pos: Tensor, d_max: float) -> Tensor:
    """Σ_t d_sat(|μ_k(t) - x^e(t)|).

    means: (B, N, K, T, 2), ego_pos: (B, T, 2) -> (B, N, K)
    """
    return saturate(mode_distances(means, ego_pos), d_max).sum(-1)


def speed_feature(means: Tensor, ref_speed: Tensor, dt: float) -> Tensor:
    """-Σ_t |v_k(t) - v̄|. means: (B, N, K, T, 2), ref_speed: (B, N) -> (B, N, K)"""
    return -(mode_speeds(means, dt) - ref_speed[:, :, None, None]).abs().sum(-1)


def lane_feature(means: Tensor, ref_path: Tensor) -> Tensor:
    """-Σ_t |μ_k(t) - x̄(t)|. means: (B, N, K, T, 2), ref_path: (B, N, T, 2) -> (B, N, K)"""
    dev = ((means - ref_path[:, :, None]) ** 2).sum(-1)
    return -torch.sqrt(dev + 1e-12).sum(-1)


def reward_features(means: Tensor, ego_pos: Tensor, ref_speed: Tensor, ref_path: Tensor,
                    dt: float, d_max: float) -> Tensor:
    """Reward features summed over the horizon, per agent and mode.

    Args:
        means: (B, N, K, T, 2) predicted mode means (the agent's candidate paths).
        ego_pos: (B, T, 2) ego positions at t = 1..T; pass zeros and add
            :func:`distance_feature` later to split static and plan-dependent parts.
        ref_speed: (B, N) desired speeds v̄ [m/s].
        ref_path: (B, N, T, 2) the agents' reference positions x̄^i(t).
        dt: step [s]; d_max: distance cap [m].
    Returns:
        features: (B, N, K, D=3)
    """
    return torch.stack([speed_feature(means, ref_speed, dt), distance_feature(means, ego_pos, d_max),
                        lane_feature(means, ref_path)], dim=-1)


def boltzmann_log_likelihood(features: Tensor, particles: Tensor, probs: Tensor, rationality: float) -> Tensor:
    """Modified Boltzmann log-likelihood log p̂_k(φ_m) of each mode for each particle.

    Args:
        features: (B, N, K, D) summed reward features.
        particles: (B, N, M, D) behaviour parameters φ_m.
        probs: (B, N, K) predictor's mode probabilities p_k (0 allowed: that
            mode gets log-likelihood -inf).
        rationality: λ.
    Returns:
        (B, N, M, K), a log-softmax over K.
    """
    reward = torch.einsum("bnmd,bnkd->bnmk", particles, features)
    return torch.log_softmax(torch.log(probs)[:, :, None, :] + rationality * reward, dim=-1)
