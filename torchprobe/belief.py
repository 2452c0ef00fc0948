"""Particle belief over behaviour parameters (DESIGN.md item 9).

Initialise from N(φ̂, Σ); each control step, after the agents move, weight each
particle by the likelihood of the observed motion under the predicted modes,
mixed by p̂_k(φ_m) evaluated on the ego's executed motion; normalise in log
space; resample systematically when the effective sample size drops, with a
small jitter so the filter can follow a driver who changes behaviour.
"""
from __future__ import annotations

import math

from typing import Optional, Sequence, Union

import torch

from .types import ParticleBelief

Tensor = torch.Tensor


def init_belief(mean: Tensor, cov: Tensor, batch_size: int, num_agents: int, num_particles: int,
                generator: Optional[torch.Generator] = None) -> ParticleBelief:
    """Draw M particles per agent from N(mean, cov), uniform weights.

    Args:
        mean: (D,) or (B, N, D) prior mean φ̂.
        cov: (D, D) prior covariance Σ (SPD).
    Returns:
        ParticleBelief with particles (B, N, M, D).
    """
    D = cov.shape[-1]
    mean = mean.expand(batch_size, num_agents, D)
    chol = torch.linalg.cholesky(cov)
    z = torch.randn(batch_size, num_agents, num_particles, D, generator=generator,
                    dtype=cov.dtype, device=cov.device)
    particles = mean[:, :, None, :] + z @ chol.transpose(-1, -2)
    lw = torch.full((batch_size, num_agents, num_particles), -math.log(num_particles),
                    dtype=cov.dtype, device=cov.device)
    return ParticleBelief(particles=particles, log_weights=lw)


#: |logsumexp| of an update's log-weights above which it is normalised a second time
_RENORMALISE_ABOVE = 1e-6


def reweight(belief: ParticleBelief, log_likelihood: Tensor, mask: Optional[Tensor] = None) -> ParticleBelief:
    """Bayes update in log space: w_m ∝ w_m * exp(log_likelihood_m).

    log_likelihood: (B, N, M); mask (B, N) bool leaves padding agents unchanged.
    A row whose likelihood is -inf (or NaN) for every particle would have no
    valid posterior; it keeps its prior weights instead.
    """
    lw = belief.log_weights + log_likelihood
    norm = torch.logsumexp(lw, dim=-1, keepdim=True)
    ok = torch.isfinite(norm)
    if mask is not None:
        ok = ok & mask[..., None]
    new = torch.where(ok, lw - torch.where(ok, norm, torch.zeros_like(norm)), belief.log_weights)
    # log-likelihoods of large magnitude (thousands: fast traffic under a sharp observer)
    # leave lw - norm off by the rounding of their size (2e-4 in float32); once more from
    # the result, whose largest entries are near 0, is exact to the dtype's rounding.
    # Only there, so that every other update keeps its bits.
    rest = torch.logsumexp(new, dim=-1, keepdim=True)
    off = ok & (rest.abs() > _RENORMALISE_ABOVE)
    if bool(off.any()):
        new = torch.where(off, new - rest, new)
    return ParticleBelief(particles=belief.particles, log_weights=new)


def effective_sample_size(belief: ParticleBelief, validate: bool = True) -> Tensor:
    """ESS = 1 / Σ w_m², (B, N); M for uniform weights, 1 for a single particle.

    ``validate``: raise ``ValueError`` unless the belief is valid (normalised
    weights: on unnormalised ones the formula is finite but wrong).
    """
    if validate:
        belief.validate()
    return torch.exp(-torch.logsumexp(2.0 * belief.log_weights, dim=-1))


#: one generator, or one per row of the batch
Generators = Union[torch.Generator, Sequence[torch.Generator], None]


def _draw(fn, shape: tuple, generator: Generators, dtype, device) -> Tensor:
    """``fn`` (torch.rand or torch.randn) of ``shape`` (B, ...): from ``generator``, or
    with a sequence of B distinct generators row b from ``generator[b]``, as if each row
    were drawn on its own (so a scene's draws do not depend on the others in its batch)."""
    if generator is None or isinstance(generator, torch.Generator):
        return fn(shape, generator=generator, dtype=dtype, device=device)
    if len(generator) != shape[0]:
        raise ValueError(f"generator: expected one per row ({shape[0]}), got {len(generator)}")
    return torch.cat([fn((1, *shape[1:]), generator=g, dtype=dtype, device=device) for g in generator]) \
        if shape[0] else fn(shape, dtype=dtype, device=device)


def systematic_resample(belief: ParticleBelief, generator: Generators = None,
                        jitter_std: float | Tensor = 0.0, threshold: float = 1.0,
                        mask: Optional[Tensor] = None, validate: bool = True) -> tuple[ParticleBelief, Tensor]:
    """Systematic resampling of the rows whose ESS < threshold * M.

    One uniform offset per row, M evenly spaced positions in the weights' CDF.
    Resampled particles get Gaussian jitter (std ``jitter_std``, scalar or (D,))
    and uniform weights; other rows are returned unchanged. ``generator``: one, or a
    sequence of B distinct ones (scene b's draws from its own, the same as resampling
    that scene alone). ``validate``: raise ``ValueError`` unless the belief is valid
    (normalised weights; with every weight -inf there is no distribution to draw from).

    Returns:
        (belief, resampled (B, N) bool)
    """
    if validate:
        belief.validate()
    B, N, M, D = belief.particles.shape
    dtype, device = belief.particles.dtype, belief.particles.device
    do = effective_sample_size(belief, validate=False) < threshold * M
    if mask is not None:
        do = do & mask
    w = belief.log_weights.exp()
    cdf = torch.cumsum(w, dim=-1)
    cdf = cdf / cdf[..., -1:]  # guard against rounding: last entry exactly 1
    u0 = _draw(torch.rand, (B, N, 1), generator, dtype, device)
    pos = (u0 + torch.arange(M, dtype=dtype, device=device)) / M
    idx = torch.searchsorted(cdf.contiguous(), pos.contiguous(), right=True).clamp(max=M - 1)
    new = torch.gather(belief.particles, 2, idx[..., None].expand(B, N, M, D))
    jitter = torch.as_tensor(jitter_std, dtype=dtype, device=device)
    if bool((jitter > 0).any()):
        new = new + _draw(torch.randn, tuple(new.shape), generator, dtype, device) * jitter
    uniform = torch.full_like(belief.log_weights, -math.log(M))
    particles = torch.where(do[..., None, None], new, belief.particles)
    log_weights = torch.where(do[..., None], uniform, belief.log_weights)
    return ParticleBelief(particles=particles, log_weights=log_weights), do


def rejuvenate(belief: ParticleBelief, mean: Tensor, cov: Tensor, rate: float,
               generator: Generators = None, mask: Optional[Tensor] = None) -> ParticleBelief:
    """The transition of a parameter that may switch: φ_t = φ_{t-1} with probability
    1 - rate, else a fresh draw from the prior N(mean, cov).

    The predicted belief (1 - rate) b + rate N(mean, cov) is represented by
    replacing n = max(1, round(rate M)) particles (at most M - 1), picked uniformly at random, with
    prior draws that carry the mass ``rate`` (rate / n each); the others keep their
    relative weights, rescaled to 1 - rate. The kept particles are a uniform
    subsample, so they still represent b.

    Args:
        belief: particles (B, N, M, D).
        mean: (D,) prior mean; cov: (D, D) prior covariance (SPD).
        rate: switch probability per step, in [0, 1).
        generator: one, or a sequence of B distinct ones (as in :func:`systematic_resample`).
        mask: (B, N) rows to transition (others unchanged).
    Returns:
        the predicted belief (same shapes).
    """
    B, N, M, D = belief.particles.shape
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"rate: expected a value in [0, 1), got {rate}")
    if rate == 0.0 or M < 2:
        return belief
    dtype, device = belief.particles.dtype, belief.particles.device
    n = min(M - 1, max(1, round(rate * M)))
    # n distinct indices per row: the n smallest of M uniform keys
    idx = _draw(torch.rand, (B, N, M), generator, dtype, device).argsort(dim=-1)[..., :n]
    chol = torch.linalg.cholesky(cov.to(dtype=dtype, device=device))
    z = _draw(torch.randn, (B, N, n, D), generator, dtype, device)
    fresh = mean.to(dtype=dtype, device=device) + z @ chol.transpose(-1, -2)
    fresh_mask = torch.zeros(B, N, M, dtype=torch.bool, device=device).scatter(-1, idx, True)
    kept = torch.where(fresh_mask, torch.full_like(belief.log_weights, -math.inf), belief.log_weights)
    kept = kept - torch.logsumexp(kept, dim=-1, keepdim=True) + math.log1p(-rate)
    lw = torch.where(fresh_mask, torch.full_like(kept, math.log(rate / n)), kept)
    particles = belief.particles.scatter(2, idx[..., None].expand(B, N, n, D), fresh)
    if mask is not None:
        particles = torch.where(mask[..., None, None], particles, belief.particles)
        lw = torch.where(mask[..., None], lw, belief.log_weights)
    return ParticleBelief(particles=particles, log_weights=lw)


def posterior_mean_cov(belief: ParticleBelief, validate: bool = True) -> tuple[Tensor, Tensor]:
    """Weighted mean (B, N, D) and covariance (B, N, D, D) of the particles.

    ``validate``: raise ``ValueError`` unless the belief is valid (normalised weights).
    """
    if validate:
        belief.validate()
    w = belief.log_weights.exp()[..., None]
    mean = (w * belief.particles).sum(dim=-2)
    c = belief.particles - mean[..., None, :]
    cov = (w * c).transpose(-1, -2) @ c
    return mean, cov


def gaussian_log_pdf_2d(x: Tensor, mean: Tensor, cov: Tensor) -> Tensor:
    """log N(x; mean, cov) for 2-D points, broadcast over leading dims -> (...)."""
    a, b, c, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 0], cov[..., 1, 1]
    det = a * d - b * c
    dx = x[..., 0] - mean[..., 0]
    dy = x[..., 1] - mean[..., 1]
    maha = (d * dx * dx - (b + c) * dx * dy + a * dy * dy) / det
    return -0.5 * maha - 0.5 * torch.log(det) - torch.log(torch.tensor(2 * torch.pi, dtype=x.dtype, device=x.device))


def observation_log_likelihood(log_p_hat: Tensor, observed: Tensor, means: Tensor, covs: Tensor) -> Tensor:
    """log Σ_k p̂_k(φ_m) N(observed; μ_k, C_k) for each particle.

    Args:
        log_p_hat: (B, N, M, K) Boltzmann log-likelihoods on the executed ego motion.
        observed: (B, N, 2) observed agent positions.
        means: (B, N, K, 2), covs: (B, N, K, 2, 2) the modes' prediction for that step.
    Returns:
        (B, N, M)
    """
    log_obs = gaussian_log_pdf_2d(observed[:, :, None], means, covs)  # (B, N, K)
    return torch.logsumexp(log_p_hat + log_obs[:, :, None, :], dim=-1)
