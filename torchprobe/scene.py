"""A batch of planning problems, validated once and prepared for the inner loop.

Everything that does not depend on the ego's controls (inverse covariances,
the Bures part of W, the plan-independent reward features, log p_k) is computed
here once per replanning step, so the optimiser's inner loop only does cheap
elementwise work.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

import torch

from .barrier import precision_2x2
from .behaviour import DISTANCE_FEATURE, NUM_FEATURES, reward_features
from .config import ObjectiveConfig
from .risk import ego_covariance, mode_bures_sq
from .types import (AgentReference, EgoState, GaussianMixture, ParticleBelief, _check_finite, _check_tensor,
                    check_consistent)

Tensor = torch.Tensor


@dataclass(frozen=True)
class PreparedScene:
    """Inputs of the objective with plan-independent parts precomputed.

    Fields (shapes):
        state0: (B, 4) ego start; reference: (B, T+1, 4).
        prediction: sanitized GaussianMixture (padding made harmless).
        prec: (B, N, K, T, 2, 2) inverse mode covariances.
        bures2: (B, N, K, T) squared Bures distance ego-vs-mode.
        particles: (B, N, M, D) or None; log_weights: (B, N, M) or None.
        static_logits: (B, N, K, M) log p_k + λ φ_m·F_k with the distance feature
            left out, or None without a belief (modes before particles, so that the
            inner loop's reductions over particles run on the contiguous dim).
        info_static: (S (B, N, K), C̄ (B, N, 1), λφ_d (B, N, 1, M)), the
            plan-independent sums of the information gain (see costs/information.py).
        q, r: (4,), (2,) diagonal cost weights.
    """

    state0: Tensor
    reference: Tensor
    prediction: GaussianMixture
    prec: Tensor
    bures2: Tensor
    particles: Optional[Tensor]
    log_weights: Optional[Tensor]
    static_logits: Optional[Tensor]
    info_static: Optional[tuple]
    q: Tensor
    r: Tensor
    cfg: ObjectiveConfig

    @property
    def batch_size(self) -> int:
        return self.state0.shape[0]

    @property
    def horizon(self) -> int:
        return self.reference.shape[1] - 1

    @property
    def mask(self) -> Tensor:
        return self.prediction.mask


def prepare_scene(ego: EgoState, reference: Tensor, prediction: GaussianMixture, cfg: ObjectiveConfig,
                  belief: Optional[ParticleBelief] = None, agents: Optional[AgentReference] = None,
                  validate: bool = True, native: bool = False) -> PreparedScene:
    """Validate the inputs (optional) and precompute the plan-independent parts.

    Args:
        ego: EgoState (B, 4).
        reference: (B, T+1, 4) reference trajectory, step 0 the current state.
        prediction: GaussianMixture with means (B, N, K, T, 2).
        cfg: objective hyperparameters.
        belief: ParticleBelief (B, N, M, D); required when cfg.alpha3 > 0.
        agents: AgentReference (what each agent wants); required with a belief.
        native: compute them in one C++ call (``torch.ops.torchprobe.prepare_scene``,
            the native kernels loaded, CPU float32/float64); the torch code below is
            its reference.
    """
    if validate:
        ego.validate()
        prediction.validate()
        _check_tensor("reference", reference, 3, (4,), floating=True)
        _check_finite("reference", reference)
        check_consistent({"ego.state": ego.state, "reference": reference, "prediction.means": prediction.means,
                          "belief.particles": None if belief is None else belief.particles,
                          "agents.speed": None if agents is None else agents.speed})
        B, T = ego.batch_size, prediction.horizon
        if tuple(reference.shape) != (B, T + 1, 4):
            raise ValueError(f"reference: expected shape {(B, T + 1, 4)} (B, T+1, 4), got {tuple(reference.shape)}")
        if prediction.batch_size != B:
            raise ValueError(f"prediction.means: expected batch {B}, got {prediction.batch_size}")
        if belief is not None:
            belief.validate(dim=NUM_FEATURES)
            if tuple(belief.particles.shape[:2]) != (B, prediction.num_agents):
                raise ValueError(
                    f"particles: expected leading dims {(B, prediction.num_agents)}, got {tuple(belief.particles.shape)}")
        if agents is not None:
            agents.validate(prediction.num_agents, T, batch_size=B)
    if cfg.alpha3 > 0 and (belief is None or agents is None):
        raise ValueError("belief/agents: both are required when objective.alpha3 > 0 (probing)")

    dtype, device = prediction.means.dtype, prediction.means.device
    if native and device.type == "cpu" and dtype in (torch.float32, torch.float64):
        return _prepare_native(ego, reference, prediction, cfg, belief, agents)
    pred = prediction.sanitized()
    T = pred.horizon
    ego_cov = ego_covariance(T, cfg.dt, cfg.risk.ego_sigma0, cfg.risk.ego_sigma_growth, dtype=dtype, device=device)
    static_logits = particles = log_weights = info_static = None
    if belief is not None and agents is not None:
        particles, log_weights = belief.particles, belief.log_weights
        feats = reward_features(pred.means, torch.zeros_like(reference[:, 1:, :2]), agents.speed, agents.path,
                                cfg.dt, cfg.behaviour.distance_cap)
        feats = feats.clone()
        feats[..., DISTANCE_FEATURE] = 0.0  # added per iteration from the plan
        reward = torch.einsum("bnmd,bnkd->bnkm", particles, feats)
        # log of a zero probability clamped to a finite stand-in: such a mode is never
        # probed (InformationTerm masks it) and must not put -inf into the gradient
        log_p = torch.log(pred.probs.clamp_min(torch.finfo(dtype).tiny))
        static_logits = log_p[..., None] + cfg.behaviour.rationality * reward
        w = log_weights.exp()
        phi_scaled = cfg.behaviour.rationality * particles[..., DISTANCE_FEATURE][:, :, None, :]
        info_static = (
            (w[:, :, None, :] * static_logits).sum(-1),  # S_k = Σ_m w_m s_mk      (B, N, K)
            (w[:, :, None, :] * phi_scaled).sum(-1),  # C̄ = Σ_m w_m λ φ_d,m     (B, N, 1)
            phi_scaled,  # λ φ_d,m                                              (B, N, 1, M)
        )
    return PreparedScene(
        state0=ego.state, reference=reference, prediction=pred,
        prec=precision_2x2(pred.covs), bures2=mode_bures_sq(ego_cov, pred.covs),
        particles=particles, log_weights=log_weights, static_logits=static_logits, info_static=info_static,
        q=torch.tensor(cfg.utility.q, dtype=dtype, device=device),
        r=torch.tensor(cfg.utility.r, dtype=dtype, device=device),
        cfg=cfg,
    )


def _prepare_native(ego: EgoState, reference: Tensor, prediction: GaussianMixture, cfg: ObjectiveConfig,
                    belief: Optional[ParticleBelief], agents: Optional[AgentReference]) -> PreparedScene:
    p = prediction
    with_belief = belief is not None and agents is not None
    out = torch.ops.torchprobe.prepare_scene(
        p.means, p.covs, p.probs, p.mask, belief.particles if with_belief else None,
        belief.log_weights if with_belief else None, agents.speed if with_belief else None,
        agents.path if with_belief else None, cfg.dt, cfg.risk.ego_sigma0, cfg.risk.ego_sigma_growth,
        cfg.behaviour.rationality)
    means, covs, probs, prec, bures2 = out[:5]
    static_logits = info_static = particles = log_weights = None
    if with_belief:
        static_logits, S, Cbar, phi_scaled = out[5:]
        info_static = (S, Cbar, phi_scaled)
        particles, log_weights = belief.particles, belief.log_weights
    dtype, device = means.dtype, means.device
    return PreparedScene(
        state0=ego.state, reference=reference, prediction=GaussianMixture(means, covs, probs, p.mask),
        prec=prec, bures2=bures2, particles=particles, log_weights=log_weights, static_logits=static_logits,
        info_static=info_static, q=torch.tensor(cfg.utility.q, dtype=dtype, device=device),
        r=torch.tensor(cfg.utility.r, dtype=dtype, device=device), cfg=cfg)


def repeat_scene(scene: PreparedScene, repeats: int) -> PreparedScene:
    """Each scene repeated ``repeats`` times in a row (B -> B * repeats), for
    solving several initial guesses or candidate references in one batch."""
    if repeats == 1:
        return scene

    def rep(t):
        return None if t is None else t.repeat_interleave(repeats, dim=0)

    p = scene.prediction
    return PreparedScene(
        state0=rep(scene.state0), reference=rep(scene.reference),
        prediction=GaussianMixture(rep(p.means), rep(p.covs), rep(p.probs), rep(p.mask)),
        prec=rep(scene.prec), bures2=rep(scene.bures2), particles=rep(scene.particles),
        log_weights=rep(scene.log_weights), static_logits=rep(scene.static_logits),
        info_static=None if scene.info_static is None else tuple(rep(t) for t in scene.info_static),
        q=scene.q, r=scene.r, cfg=scene.cfg,
    )


def with_reference(scene: PreparedScene, reference: Tensor) -> PreparedScene:
    """The same scene with another reference (B, T+1, 4)."""
    return dataclasses.replace(scene, reference=reference)


def with_mode_probs(scene: PreparedScene, probs: Tensor) -> PreparedScene:
    """The same scenes with the modes weighed by ``probs (B, N, K)`` instead: the
    prediction's p_k and the log p_k inside the static logits (padding agents keep
    the uniform stand-in of :meth:`GaussianMixture.sanitized`)."""
    p = scene.prediction
    probs = torch.where(p.mask[..., None], probs, p.probs)
    out = dataclasses.replace(scene, prediction=dataclasses.replace(p, probs=probs))
    if scene.static_logits is None:
        return out
    tiny = torch.finfo(probs.dtype).tiny
    shift = torch.log(probs.clamp_min(tiny)) - torch.log(p.probs.clamp_min(tiny))  # (B, N, K)
    static_logits = scene.static_logits + shift[..., None]
    S, Cbar, phi = scene.info_static
    # S_k = Σ_m w_m s_mk moves by shift_k Σ_m w_m: exactly S where the probabilities are the same
    w_sum = scene.log_weights.exp().sum(-1)[..., None]  # (B, N, 1)
    return dataclasses.replace(out, static_logits=static_logits, info_static=(S + shift * w_sum, Cbar, phi))
