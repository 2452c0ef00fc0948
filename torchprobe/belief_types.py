"""A particle belief over driver types: a regime-switching particle filter.

A types belief holds C equal sets of M / C particles, set c (particles
[c M/C, (c+1) M/C)) for "φ of a driver of type c". Its weights are π_c w_m:
the type's posterior mass times the particle's weight within its set. Every
consumer (the planner's information term, the mode probabilities) sees a plain
ParticleBelief; the type-aware steps here keep each set alive, resampled within
itself with its mass, however small that mass: a driver who switches type
finds particles of its new type waiting, and the type's mass follows the
discrete Markov chain exactly (a hidden-Markov filter over the type, with
particles for φ within each type).

Shapes: B scenes, N agents, C types, M particles (M/C per type), D = 3.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

from .belief import systematic_resample
from .types import ParticleBelief

Tensor = torch.Tensor

#: Share of a set redrawn from its type's prior at each switch transition: the
#: draws that carry a switching driver's new φ.
FRESH_SHARE = 0.1


def _split(belief: ParticleBelief, num_types: int) -> tuple[Tensor, Tensor]:
    """(log π (B, N, C), log w within each set (B, N, C, M/C)), w normalised per set
    (a set of mass 0 gets uniform weights)."""
    B, N, M = belief.log_weights.shape
    lw = belief.log_weights.reshape(B, N, num_types, M // num_types)
    log_pi = torch.logsumexp(lw, dim=-1)
    within = lw - log_pi[..., None]
    uniform = torch.full_like(within, -math.log(M // num_types))
    return log_pi, torch.where(torch.isfinite(log_pi)[..., None], within, uniform)


def _join(log_pi: Tensor, within: Tensor) -> Tensor:
    """The flat log weights (B, N, M) of type masses and within-set weights."""
    B, N, C, Mc = within.shape
    return (log_pi[..., None] + within).reshape(B, N, C * Mc)


def type_probabilities(belief: ParticleBelief, num_types: int) -> Tensor:
    """π, the posterior probability of each type, (B, N, C)."""
    return _split(belief, num_types)[0].exp()


def init_type_belief(type_means: Tensor, type_std: float, type_probs: Tensor, batch_size: int, num_agents: int,
                     num_particles: int, generator: Optional[torch.Generator] = None) -> ParticleBelief:
    """The types prior: M / C particles per type c drawn from N(type_means[c], type_std² I),
    weights type_probs[c] / (M / C).

    Args:
        type_means: (C, D); type_probs: (C,) positive, summing to 1.
        num_particles: M, a multiple of C.
    Returns:
        ParticleBelief with particles (B, N, M, D).
    """
    C, D = type_means.shape
    if num_particles % C:
        raise ValueError(f"num_particles: expected a multiple of the {C} types, got {num_particles}")
    Mc = num_particles // C
    z = torch.randn(batch_size, num_agents, C, Mc, D, generator=generator, dtype=type_means.dtype,
                    device=type_means.device)
    particles = (type_means[:, None, :] + type_std * z).reshape(batch_size, num_agents, num_particles, D)
    log_pi = torch.log(type_probs).expand(batch_size, num_agents, C)
    within = torch.full((batch_size, num_agents, C, Mc), -math.log(Mc), dtype=type_means.dtype,
                        device=type_means.device)
    return ParticleBelief(particles=particles, log_weights=_join(log_pi, within))


def switch_types(belief: ParticleBelief, type_means: Tensor, type_std: float, type_probs: Tensor, rate: float,
                 generator: Optional[torch.Generator] = None, mask: Optional[Tensor] = None) -> ParticleBelief:
    """The Markov transition of a driver's type: with probability ``rate`` its type is
    redrawn from ``type_probs`` (q) and its φ from that type's prior, else both kept.

        π'_c = (1 - rate) π_c + rate q_c

    Within set c the predicted φ-distribution mixes the posterior (mass
    (1 - rate) π_c) with the type's prior (mass rate q_c): n = max(1,
    round(FRESH_SHARE M/C)) of its particles, picked at random, are replaced by
    prior draws carrying the prior's share; the kept ones, a uniform subsample,
    carry the posterior's.

    Args:
        belief: a types belief, particles (B, N, M, D), M = C (M/C).
        type_means: (C, D); type_probs: (C,); rate in [0, 1).
        mask: (B, N) rows to transition (others unchanged).
    Returns:
        the predicted belief (same shapes).
    """
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"rate: expected a value in [0, 1), got {rate}")
    B, N, M, D = belief.particles.shape
    C = type_means.shape[0]
    Mc = M // C
    if rate == 0.0 or Mc < 2:
        return belief
    dtype, device = belief.particles.dtype, belief.particles.device
    log_pi, within = _split(belief, C)
    log_q = torch.log(type_probs.to(dtype=dtype, device=device))
    log_stay = math.log1p(-rate) + log_pi  # (B, N, C)
    log_new = math.log(rate) + log_q
    log_pi_next = torch.logaddexp(log_stay, log_new)
    n = min(Mc - 1, max(1, round(FRESH_SHARE * Mc)))
    idx = torch.rand(B, N, C, Mc, generator=generator, dtype=dtype, device=device).argsort(dim=-1)[..., :n]
    fresh = torch.zeros(B, N, C, Mc, dtype=torch.bool, device=device).scatter(-1, idx, True)
    kept = torch.where(fresh, torch.full_like(within, -math.inf), within)
    kept = kept - torch.logsumexp(kept, dim=-1, keepdim=True) + (log_stay - log_pi_next)[..., None]
    w_new = (log_new - log_pi_next)[..., None] - math.log(n)
    within_next = torch.where(fresh, w_new.expand_as(within), kept)
    z = torch.randn(B, N, C, n, D, generator=generator, dtype=dtype, device=device)
    draws = type_means.to(dtype=dtype, device=device)[:, None, :] + type_std * z
    particles = belief.particles.reshape(B, N, C, Mc, D).scatter(3, idx[..., None].expand(B, N, C, n, D), draws)
    particles = particles.reshape(B, N, M, D)
    lw = _join(log_pi_next, within_next)
    if mask is not None:
        particles = torch.where(mask[..., None, None], particles, belief.particles)
        lw = torch.where(mask[..., None], lw, belief.log_weights)
    return ParticleBelief(particles=particles, log_weights=lw)


def resample_within_types(belief: ParticleBelief, num_types: int, generator: Optional[torch.Generator] = None,
                          jitter_std: float = 0.0, threshold: float = 1.0,
                          mask: Optional[Tensor] = None) -> tuple[ParticleBelief, Tensor]:
    """:func:`systematic_resample` of each type's set on its own (its ESS within the
    set below ``threshold`` M/C), the types' masses unchanged: a type of tiny mass
    keeps its M/C particles.

    Returns:
        (belief, resampled (B, N) bool: any set of the row resampled)
    """
    B, N, M, D = belief.particles.shape
    C, Mc = num_types, M // num_types
    log_pi, within = _split(belief, C)
    sets = ParticleBelief(particles=belief.particles.reshape(B, N * C, Mc, D), log_weights=within.reshape(B, N * C, Mc))
    set_mask = None if mask is None else mask[..., None].expand(B, N, C).reshape(B, N * C)
    new, did = systematic_resample(sets, generator=generator, jitter_std=jitter_std, threshold=threshold,
                                   mask=set_mask, validate=False)
    lw = _join(log_pi, new.log_weights.reshape(B, N, C, Mc))
    out = ParticleBelief(particles=new.particles.reshape(B, N, M, D), log_weights=lw)
    return out, did.reshape(B, N, C).any(-1)
