"""The planner's mode probabilities from the drivers' own model, one set per
candidate reference (belief ``observation: driver``).

The belief that scores the drivers with their own reward model
(:mod:`.driver_likelihood`) also predicts them with it: for each of the ego's
candidate references c, each agent's choice among its candidate accelerations
is the Boltzmann choice of that module with the ego moving along c's path
(instead of at its current velocity), and each candidate acceleration counts
for the predicted mode whose speed profile is nearest:

    p̃_ck = (1 - ε) Σ_m w_m Σ_{a → k} P(a | φ_m, ego on c) + ε p_k

(p_k the predictor's, ε = ``driver_prediction_share``).

Why per candidate: whether a defensive driver yields depends on whether the ego
noses in, which is what the candidates differ in. One p̃ on the ego's previous
plan kept an ego that had dropped back believing that a driver it knew to be
defensive would hold his speed (scene A.1 merged behind the last car). Why the
predictor's share: without it, in Monte Carlo seed 5040 the belief was sure an
aggressive driver was defensive, his "hold" mode fell below the safety layer's
probability floor, and the ego cut in 4.8 m ahead of him and was hit.

Shapes: B scenes, C candidates, N agent slots, J = N other vehicles (the ego
first), K modes, A driver candidates, M particles, T planner steps, S driver steps.
"""
from __future__ import annotations

import numpy as np
import torch

from ..behaviour import mode_speeds
from ..config import BeliefConfig
from ..driver_model import driver_features
from ..observation import SceneObservation
from ..predictors.lanes import project_to_polyline
from ..types import GaussianMixture, ParticleBelief
from .driver_likelihood import choice_log_probs, keep_lines, lane_snapshot

Tensor = torch.Tensor


def resample_path(start: Tensor, path: Tensor, dt: float, times: Tensor) -> Tensor:
    """Positions of ``path (..., T, 2)`` (at dt, ..., T dt after ``start (..., 2)``)
    at ``times (S,)`` [s]: linear between the steps, its last step's velocity held
    beyond them. -> (..., S, 2)"""
    full = torch.cat([start[..., None, :], path], dim=-2)  # (..., T+1, 2)
    T = path.shape[-2]
    f = times / dt
    i0 = f.floor().clamp(0, T - 1).long()
    frac = (f - i0.to(f.dtype))[:, None]
    a, b = full[..., i0, :], full[..., i0 + 1, :]
    return a + frac * (b - a)


def candidate_modes(prediction: GaussianMixture, speed0: Tensor, accelerations: tuple[float, ...], dt: float,
                    max_speed: float) -> Tensor:
    """Which predicted mode each driver candidate acceleration counts for: the mode
    whose mean path's speed is nearest to the candidate's over the horizon
    (Σ_t |v_k(t) - v_a(t)|), among the modes the prediction allows (p_k > 0).

    speed0: (B, N) [m/s] -> (B, N, A, K) one-hot
    """
    p = prediction.sanitized()
    v_k = mode_speeds(p.means, dt)  # (B, N, K, T)
    T = v_k.shape[-1]
    acc = torch.tensor(accelerations, dtype=v_k.dtype, device=v_k.device)
    t = dt * torch.arange(1, T + 1, dtype=v_k.dtype, device=v_k.device)
    v_a = (speed0.to(v_k.dtype)[..., None, None] + acc[:, None] * t).clamp(0.0, max_speed)  # (B, N, A, T)
    cost = (v_k[:, :, None] - v_a[:, :, :, None]).abs().sum(-1)  # (B, N, A, K)
    cost = torch.where(p.probs[:, :, None] > 0, cost, torch.full_like(cost, torch.inf))
    return torch.nn.functional.one_hot(cost.argmin(-1), p.num_modes).to(v_k.dtype)


def driver_mode_probs(obs: SceneObservation, belief: ParticleBelief, prediction: GaussianMixture, ego_paths: Tensor,
                      dt: float, v_bar: Tensor, cfg: BeliefConfig) -> Tensor:
    """p̃ per candidate reference, (B, C, N, K).

    Args:
        obs: the observation now (the road the drivers see).
        belief: the belief after this step's update (particles on the drivers' φ).
        prediction: the planner's prediction (B, N, K, T); padding agents and
            agents without a lane keep its probabilities.
        ego_paths: (B, C, T, 2) the ego's position along each candidate at dt .. T dt.
        dt: [s] the planner's step; v_bar: (B, N) the agents' desired speeds [m/s].
        cfg: the belief's settings (``driver``, ``driver_rationality``).
    """
    dcfg = cfg.driver
    B, C, T, _ = ego_paths.shape
    N = prediction.num_agents
    snap = lane_snapshot(obs)
    f64 = torch.float64
    tau = dcfg.dt * torch.arange(1, dcfg.steps + 1, dtype=f64, device=ego_paths.device)  # (S,)
    S = tau.shape[0]
    ego = resample_path(obs.ego[:, None, :2].to(f64).expand(B, C, 2), ego_paths.to(f64), dt, tau)  # (B, C, S, 2)
    cl, _ = keep_lines(obs)
    proj = project_to_polyline(ego.reshape(B, 1, C * S, 2), cl[:, :, None])  # (B, N, C S)
    ego_sl = torch.stack([proj.s, proj.lateral], -1).reshape(B, N, C, S, 2)
    # the other agents at constant velocity, as the drivers assume them
    o = snap.others  # (B, N, J, 4)
    cv = torch.stack([o[..., 0:1] + o[..., 2:3] * tau, o[..., 1:2] + o[..., 3:4] * tau], -1)  # (B, N, J, S, 2)
    paths = cv[:, :, None].expand(B, N, C, -1, S, 2).clone()
    paths[:, :, :, 0] = ego_sl
    paths = paths.transpose(1, 2)  # (B, C, N, J, S, 2)
    J = o.shape[2]

    def per_candidate(x: Tensor) -> np.ndarray:  # (B, N, ...) -> (B C N, ...)
        return x[:, None].expand(B, C, *x.shape[1:]).reshape(B * C * N, *x.shape[2:]).detach().cpu().numpy()

    vb = torch.as_tensor(v_bar, dtype=f64).expand(B, N)
    feats, margin = driver_features(per_candidate(snap.state), per_candidate(o), per_candidate(snap.others_mask),
                                    dcfg, per_candidate(vb),
                                    paths=paths.reshape(B * C * N, J, S, 2).detach().cpu().numpy())
    A = feats.shape[1]
    particles = belief.particles[:, None].expand(B, C, *belief.particles.shape[1:])
    log_p = choice_log_probs(feats.reshape(B, C, N, A, 3), margin.reshape(B, C, N, A), particles.to(f64),
                             cfg.driver_rationality)  # (B, C, N, M, A)
    w = torch.softmax(belief.log_weights.to(f64), dim=-1)  # (B, N, M)
    p_a = (w[:, None, :, :, None] * log_p.exp()).sum(-2)  # (B, C, N, A)
    onehot = candidate_modes(prediction, snap.state[..., 2], dcfg.candidates, dt, dcfg.max_speed)  # (B, N, A, K)
    probs = torch.einsum("bcna,bnak->bcnk", p_a, onehot.to(f64))
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(torch.finfo(f64).tiny)
    # a share of the predictor's own p_k: where the belief is wrong and sure of it, the
    # modes the predictor finds likely still weigh, and stay guarded by the safety layer
    eps = cfg.driver_prediction_share
    probs = (1.0 - eps) * probs + eps * prediction.sanitized().probs.to(f64)[:, None]
    keep = (snap.ok & prediction.mask)[:, None, :, None]
    return torch.where(keep, probs, prediction.probs.to(f64)[:, None]).to(prediction.probs.dtype)
