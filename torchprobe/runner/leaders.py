"""Which of an agent's predicted modes it could choose, given the agent ahead of it.

The ego's model of a driver (a Boltzmann choice among the predicted modes,
:mod:`torchprobe.behaviour`) explains every change of speed by the driver's φ
and the ego. A driver closing on a slower leader brakes whatever its φ: the
reward drivers never plan below a bumper gap to the car ahead
(:mod:`torchprobe.envs.reward_driver`), and nor does a human. Left in, such
braking reads as yielding to the ego (scene A.2: the aggressive trailing driver,
behind the yielding middle one, rose to φ̂₂ 0.72, above the defensive driver
it was following). So the belief update leaves out the modes a driver could not
take, here the ones that run into its leader.

Geometry, per scene, from the prediction alone (each agent's mean path
Σ_k p_k μ_k(t), t = 1..T): agent j leads agent i if at t = 1 it is ahead of i
along i's direction of travel and their bodies overlap sideways (centre offset
below the width). Mode k of i is infeasible if along that direction it comes
closer than ``min_gap`` bumper to bumper to j's mean path at any t where the
two still overlap sideways, or closer than it is at t = 1 if it is closer
already. If no mode is feasible, all count
(an emergency says nothing about φ either way, and an empty set has no
likelihood).

Shapes: B scenes, N agents, K modes, T steps.
"""
from __future__ import annotations

import torch

from ..types import GaussianMixture

Tensor = torch.Tensor


def leader_feasible_modes(prediction: GaussianMixture, vehicle_length: float, vehicle_width: float,
                          min_gap: float) -> Tensor:
    """(B, N, K) bool: modes that keep ``min_gap`` [m] (bumper to bumper, along the
    agent's direction) to every agent leading it; all True for agents without a
    leader, padding, or agents standing still."""
    pred = prediction.sanitized()
    means, mask = pred.means, pred.mask  # (B, N, K, T, 2), (B, N)
    B, N, K, T, _ = means.shape
    feasible = torch.ones(B, N, K, dtype=torch.bool, device=means.device)
    if N < 2 or T < 2:
        return feasible
    mean_path = (pred.probs[..., None, None] * means).sum(2)  # (B, N, T, 2)
    step = mean_path[:, :, 1] - mean_path[:, :, 0]
    norm = step.norm(dim=-1, keepdim=True)
    moving = norm[..., 0] > 1e-6
    tangent = step / norm.clamp_min(1e-6)  # (B, N, 2)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], -1)
    rel = mean_path[:, None, :, 0] - mean_path[:, :, None, 0]  # (B, i, j, 2): j relative to i at t = 1
    ahead = (rel * tangent[:, :, None]).sum(-1)
    side = (rel * normal[:, :, None]).sum(-1)
    eye = torch.eye(N, dtype=torch.bool, device=means.device)
    lead = (ahead > 0) & (side.abs() < vehicle_width) & mask[:, None, :] & mask[:, :, None] & ~eye
    lead &= moving[:, :, None]
    if not bool(lead.any()):
        return feasible
    # separation along i's direction between mode k of i and j's mean path, (B, i, j, K, T),
    # counted only at the steps where the bodies still overlap sideways (a leader that
    # leaves the lane, or crosses it, stops constraining i once it is out of the way)
    rel_t = mean_path[:, None, :, None] - means[:, :, None]
    sep = (rel_t * tangent[:, :, None, None, None]).sum(-1)
    beside = (rel_t * normal[:, :, None, None, None]).sum(-1).abs() < vehicle_width
    gap = torch.where(beside, sep - vehicle_length, torch.full_like(sep, torch.inf))
    now = (ahead - vehicle_length)[..., None]  # (B, i, j, 1) bumper gap at t = 1
    need = torch.minimum(torch.full_like(now, min_gap), now)
    ok = (gap.amin(-1) >= need - 1e-6) | ~lead[..., None]  # (B, i, j, K)
    feasible = ok.all(2)
    return feasible | ~feasible.any(-1, keepdim=True)
