"""The belief's observation model ``driver``: the drivers' own reward model
(:mod:`torchprobe.driver_model`) as the likelihood of what each driver did.

From the last observation (every vehicle, the ego included, in each agent's
own lane frame), each candidate acceleration a of agent i gets the reward
features F_a the driver itself computes, and a driver with weights φ picks it
with the Boltzmann probability

    P(a | φ) = softmax_a(λ φᵀ F_a)   over its safe candidates

(the drivers take the best one: λ → ∞; a finite λ keeps the filter alive when
the model is not exactly the driver's). The observation is the agent's speed
now, Gaussian about the speed each candidate leads to after one step:

    log ℓ_m = log Σ_a P(a | φ_m) N(v_obs; v_a, σ²)

Where no candidate is safe the driver takes the one that keeps the largest gap,
whatever its φ: that step says nothing about it.

Shapes: B scenes, N agent slots, J = N other vehicles (the ego and the other
slots), A candidates, M particles, D = 3.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..config import DriverConfig
from ..driver_model import driver_features
from ..observation import KEEP, SceneObservation
from ..predictors.lanes import project_to_polyline

Tensor = torch.Tensor


@dataclass
class LaneSnapshot:
    """Every agent's view of the road in its own lane's frame.

    Fields:
        state: (B, N, 3) the agent's [s, l, v_s] [m, m, m/s].
        others: (B, N, J, 4) the other vehicles' [s, l, v_s, v_l] (the ego first).
        others_mask: (B, N, J) bool, real entries of ``others``.
        ok: (B, N) bool, the agent is real and has a lane.
        speed: (B, N) [m/s] the agent's speed.
    """

    state: Tensor
    others: Tensor
    others_mask: Tensor
    ok: Tensor
    speed: Tensor


def keep_lines(obs: SceneObservation) -> tuple[Tensor, Tensor]:
    """Each agent's 'keep' centre line (B, N, P, 2) float64, a straight stand-in
    where it has none, and whether it has one (B, N)."""
    cl = obs.lanes.centerlines[:, :, KEEP].to(torch.float64)
    lane_ok = obs.lanes.mask[:, :, KEEP] & torch.isfinite(cl).flatten(-2).all(-1)
    P = cl.shape[-2]
    dummy = torch.zeros(P, 2, dtype=torch.float64, device=cl.device)
    dummy[:, 0] = torch.arange(P, dtype=torch.float64, device=cl.device)
    return torch.where(lane_ok[..., None, None], cl, dummy), lane_ok


def lane_snapshot(obs: SceneObservation) -> LaneSnapshot:
    """Project every vehicle of ``obs`` (current states, ego included) onto each
    agent's 'keep' centre line (float64)."""
    cur = obs.current.to(torch.float64)  # (B, N, 4)
    ego = obs.ego.to(torch.float64)[:, None]  # (B, 1, 4)
    B, N, _ = cur.shape
    real = obs.agent_mask & torch.isfinite(cur).all(-1)
    vehicles = torch.cat([ego, torch.where(real[..., None], cur, torch.zeros_like(cur))], dim=1)  # (B, 1+N, 4)
    v_ok = torch.cat([torch.isfinite(ego).all(-1), real], dim=1)
    cl, lane_ok = keep_lines(obs)
    pts = torch.where(v_ok[..., None], vehicles[..., :2], torch.zeros_like(vehicles[..., :2]))
    proj = project_to_polyline(pts[:, None], cl[:, :, None])  # (B, N, 1+N)
    rel = vehicles[:, None, :, 2] - proj.heading
    speed = vehicles[:, None, :, 3]
    frame = torch.stack([proj.s, proj.lateral, speed * torch.cos(rel), speed * torch.sin(rel)], -1)  # (B, N, 1+N, 4)
    # agent n's others: the ego (0) and every slot but its own (1 + m, m != n)
    idx = torch.tensor([[0] + [1 + m for m in range(N) if m != n] for n in range(N)], device=cur.device,
                       dtype=torch.long).reshape(N, N)
    n_ix = torch.arange(N, device=cur.device)
    others = frame[:, n_ix[:, None], idx]  # (B, N, J, 4)
    others_mask = v_ok[:, idx]  # (B, N, J)
    own = frame[:, n_ix, 1 + n_ix]  # (B, N, 4)
    return LaneSnapshot(state=own[..., :3], others=others, others_mask=others_mask, ok=real & lane_ok,
                        speed=torch.where(real, cur[..., 3], torch.zeros_like(cur[..., 3])))


def candidate_log_probs(snapshot: LaneSnapshot, particles: Tensor, v_bar: Tensor, cfg: DriverConfig,
                        rationality: float, step: float) -> tuple[Tensor, Tensor]:
    """log P(a | φ_m) of each candidate, and the speed each leads to after one step.

    Args:
        snapshot: the road as each agent saw it when it chose.
        particles: (B, N, M, D) φ.
        v_bar: (B, N) the agents' desired speeds [m/s].
        step: [s] the time to the next observation (the control period).
    Returns:
        log_p (B, N, M, A), a log-softmax over A (one-hot, the same for every φ,
        where no candidate is safe); speeds (B, N, A) [m/s].
    """
    B, N, M, _ = particles.shape
    dtype, device = particles.dtype, particles.device
    state = snapshot.state.detach().cpu().numpy().reshape(B * N, 3)
    others = snapshot.others.detach().cpu().numpy().reshape(B * N, -1, 4)
    mask = snapshot.others_mask.detach().cpu().numpy().reshape(B * N, -1)
    vb = np.broadcast_to(v_bar.detach().cpu().numpy().astype(float), (B, N)).reshape(B * N)
    feats, margin = driver_features(state, others, mask, cfg, vb)
    log_p = choice_log_probs(feats.reshape(B, N, -1, 3), margin.reshape(B, N, -1), particles, rationality)
    acc = torch.tensor(cfg.candidates, dtype=dtype, device=device)
    speeds = (snapshot.speed.to(dtype)[..., None] + acc * step).clamp(0.0, cfg.max_speed)
    return log_p, speeds


def choice_log_probs(feats: np.ndarray, margin: np.ndarray, particles: Tensor, rationality: float) -> Tensor:
    """log P(a | φ_m) = log_softmax_a(λ φ_mᵀ F_a) over the safe candidates; one-hot on
    the widest gap where none is safe.

    feats: (..., A, 3), margin: (..., A) numpy; particles: (..., M, D) -> (..., M, A)
    """
    dtype, device = particles.dtype, particles.device
    feats = torch.as_tensor(feats, dtype=dtype, device=device)
    safe = torch.as_tensor(margin >= 0.0, device=device)
    widest = torch.as_tensor(margin.argmax(-1), device=device)
    reward = torch.einsum("...md,...ad->...ma", particles, feats)
    log_p = torch.log_softmax(torch.where(safe[..., None, :], rationality * reward, torch.full_like(reward, -torch.inf)),
                              dim=-1)
    forced = torch.full(safe.shape, -torch.inf, dtype=dtype, device=device).scatter(-1, widest[..., None], 0.0)
    none_safe = ~safe.any(-1)
    return torch.where(none_safe[..., None, None], forced[..., None, :], log_p)


def driver_log_likelihood(snapshot: LaneSnapshot, particles: Tensor, v_bar: Tensor, speed_now: Tensor,
                          cfg: DriverConfig, rationality: float, speed_sigma: float, step: float) -> Tensor:
    """log Σ_a P(a | φ_m) N(speed_now; v_a, σ²) per particle, (B, N, M).

    ``snapshot`` is the road ``step`` [s] before ``speed_now (B, N)`` [m/s] was
    observed; rows that are not ``snapshot.ok`` get 0.
    """
    log_p, speeds = candidate_log_probs(snapshot, particles, v_bar, cfg, rationality, step)
    v = torch.where(torch.isfinite(speed_now), speed_now, torch.zeros_like(speed_now)).to(speeds.dtype)
    z = (v[..., None] - speeds) / speed_sigma
    log_obs = -0.5 * z * z - torch.log(torch.as_tensor(speed_sigma * (2 * torch.pi) ** 0.5, dtype=speeds.dtype))
    ll = torch.logsumexp(log_p + log_obs[:, :, None, :], dim=-1)
    return torch.where(snapshot.ok[..., None] & torch.isfinite(ll), ll, torch.zeros_like(ll))
