"""What one belief update scores, split into the parts a reward model's parameters
act on, so that the update's likelihood can be evaluated (and fitted) for any
rationality λ, distance cap d_max and feature scales s without re-running the loop:

    F_k   = [s₁ speed_k, Σ_t d_max tanh(d_kt / d_max), s₃ lane_k]
    log ℓ(φ) = logsumexp_k [ log_softmax_k(log p_k + λ φᵀ F_k) + log N_k ]

with d_kt the distance from mode k's mean to the ego's executed path at step t,
speed_k and lane_k the plan-independent features (:mod:`torchprobe.behaviour`),
p_k the update's mode probabilities and N_k the observation's likelihood under
mode k. :func:`~torchprobe.runner.belief_update.belief_log_likelihood` is this
module's :func:`update_log_likelihood` on :func:`update_inputs`: the filter and
the fit (:mod:`.behaviour_fit`) read one formula.

Shapes: B scenes, N agent slots, K modes, T steps, M particles, D = 3.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from ..behaviour import lane_feature, mode_distances, speed_feature
from ..belief import gaussian_log_pdf_2d
from ..types import AgentReference, GaussianMixture

Tensor = torch.Tensor


@dataclass
class UpdateInputs:
    """One update's parts, per (scene, agent) row: leading dims (B, N).

    Fields:
        distances: (B, N, K, T) [m] mode mean to the ego's executed path, per step.
        speed: (B, N, K) -Σ_t |v_k(t) - v̄|, the speed feature.
        lane: (B, N, K) -Σ_t |μ_k(t) - x̄(t)|, the lane-keeping feature.
        log_probs: (B, N, K) log p_k of the update (-inf: a mode left out).
        log_obs: (B, N, K) log-likelihood of the observation under each mode.
    """

    distances: Tensor
    speed: Tensor
    lane: Tensor
    log_probs: Tensor
    log_obs: Tensor

    def features(self, distance_cap: Tensor | float, scales: Sequence[Tensor | float] = (1.0, 1.0, 1.0)) -> Tensor:
        """(B, N, K, D = 3) the features F_k for ``distance_cap`` and ``scales`` (tensors
        keep their graph: the fit differentiates through them)."""
        dist = (distance_cap * torch.tanh(self.distances / distance_cap)).sum(-1)
        parts = [_scaled(s, f) for s, f in zip(scales, (self.speed, dist, self.lane))]
        return torch.stack(parts, dim=-1)


def _scaled(scale: Tensor | float, feature: Tensor) -> Tensor:
    # a factor of exactly 1 is skipped: the filter's likelihood stays bit for bit the planner model's
    return feature if isinstance(scale, (int, float)) and scale == 1.0 else scale * feature


def update_inputs(prediction: GaussianMixture, agents: AgentReference, ego_path: Tensor, observed: Tensor, dt: float,
                  mode_log_likelihood: Optional[Tensor] = None, mode_mask: Optional[Tensor] = None) -> UpdateInputs:
    """The parts of one update, (B, N, ...) rows.

    Args:
        prediction: the previous step's mixture (B, N, K, T, ·) with the update's p_k.
        agents: the agent reference used with that prediction.
        ego_path: (B, T, 2) the ego's executed / planned positions over that horizon.
        observed: (B, N, 2) the agents' observed positions now (non-finite: ignored).
        dt: [s] step.
        mode_log_likelihood: (B, N, K) the predictor's own log-likelihood of the
            observation under each previous mode, used where ``mode_mask (B, N)``
            holds instead of the position Gaussian of the modes' first step.
    """
    pred = prediction.sanitized()
    obs = torch.where(torch.isfinite(observed), observed, torch.zeros_like(observed))
    log_obs = gaussian_log_pdf_2d(obs[:, :, None], pred.means[:, :, :, 0], pred.covs[:, :, :, 0])  # (B, N, K)
    if mode_log_likelihood is not None:
        use = mode_mask[..., None] & torch.isfinite(mode_log_likelihood)
        log_obs = torch.where(use, mode_log_likelihood.to(log_obs.dtype), log_obs)
    return UpdateInputs(distances=mode_distances(pred.means, ego_path), speed=speed_feature(pred.means, agents.speed, dt),
                        lane=lane_feature(pred.means, agents.path), log_probs=torch.log(pred.probs), log_obs=log_obs)


def update_log_likelihood(inputs: UpdateInputs, particles: Tensor, rationality: Tensor | float,
                          distance_cap: Tensor | float,
                          scales: Sequence[Tensor | float] = (1.0, 1.0, 1.0)) -> Tensor:
    """log Σ_k p̂_k(φ_m) N_k per particle: inputs (B, N, ...), particles (B, N, M, D) -> (B, N, M)."""
    reward = torch.einsum("bnmd,bnkd->bnmk", particles, inputs.features(distance_cap, scales))
    log_p_hat = torch.log_softmax(inputs.log_probs[..., None, :] + rationality * reward, dim=-1)
    return torch.logsumexp(log_p_hat + inputs.log_obs[..., None, :], dim=-1)
