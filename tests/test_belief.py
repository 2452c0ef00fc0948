"""Particle belief (DESIGN.md item 9) vs direct numpy computations."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe import (ParticleBelief, effective_sample_size, init_belief, observation_log_likelihood,
                        posterior_mean_cov, reweight, systematic_resample)
from torchprobe.belief import gaussian_log_pdf_2d, rejuvenate

D64 = torch.float64


def _belief(particles, weights) -> ParticleBelief:
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(-1, keepdims=True)
    with np.errstate(divide="ignore"):
        lw = np.log(w)
    return ParticleBelief(torch.tensor(np.asarray(particles, dtype=np.float64)), torch.tensor(lw))


# --------------------------------------------------------------------------- ESS


@pytest.mark.parametrize("M", [1, 7, 100])
def test_ess_uniform_is_M(M):
    b = ParticleBelief(torch.zeros(2, 3, M, 2, dtype=torch.float64),
                       torch.full((2, 3, M), -math.log(M), dtype=torch.float64))
    torch.testing.assert_close(effective_sample_size(b), torch.full((2, 3), float(M), dtype=torch.float64),
                               rtol=1e-12, atol=0)


def test_ess_one_hot_is_1():
    w = np.zeros((2, 2, 10))
    w[..., 3] = 1.0
    b = _belief(np.zeros((2, 2, 10, 3)), w)
    torch.testing.assert_close(effective_sample_size(b), torch.ones(2, 2, dtype=torch.float64))


def test_ess_random_vs_numpy(rng):
    w = rng.dirichlet(np.ones(30) * 0.3, size=(3, 4))
    b = _belief(np.zeros((3, 4, 30, 2)), w)
    np.testing.assert_allclose(effective_sample_size(b).numpy(), 1.0 / (w**2).sum(-1), rtol=1e-10)


# --------------------------------------------------------------------------- init


@pytest.mark.parametrize("B,N", [(1, 1), (2, 3)])
def test_init_belief_moments_within_mc_error(B, N):
    M = 20000
    mean = torch.tensor([0.35, 0.45, 0.25], dtype=torch.float64)
    A = torch.tensor([[0.15, 0.0, 0.0], [0.05, 0.1, 0.0], [-0.02, 0.03, 0.08]], dtype=torch.float64)
    cov = A @ A.T
    g = torch.Generator().manual_seed(11)
    b = init_belief(mean, cov, B, N, M, generator=g)
    assert b.particles.shape == (B, N, M, 3) and b.log_weights.shape == (B, N, M)
    x = b.particles.numpy()
    S = cov.numpy()
    m_hat = x.mean(-2)
    se_m = np.sqrt(np.diag(S) / M)
    assert np.all(np.abs(m_hat - mean.numpy()) < 5 * se_m)
    c = x - m_hat[..., None, :]
    C_hat = np.einsum("bnmi,bnmj->bnij", c, c) / (M - 1)
    se_c = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / M)
    assert np.all(np.abs(C_hat - S) < 5 * se_c)


def test_init_belief_per_agent_mean():
    mean = torch.tensor([[[0.0, 0.0], [5.0, -5.0]]], dtype=torch.float64)  # (B=1, N=2, D=2)
    cov = 0.01 * torch.eye(2, dtype=torch.float64)
    b = init_belief(mean, cov, 1, 2, 4000, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(b.particles.mean(-2).numpy(), mean.numpy(), atol=5 * 0.1 / math.sqrt(4000))


@pytest.mark.parametrize("M", [7, 100, 1000])
def test_init_belief_weights_uniform_exactly_float64(M):
    """Uniform weights 1/M at float64 precision: logsumexp of the log-weights is 0."""
    b = init_belief(torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64), 1, 2, M)
    assert b.log_weights.dtype == torch.float64
    lse = torch.logsumexp(b.log_weights, -1)
    np.testing.assert_allclose(lse.numpy(), 0.0, atol=1e-13)
    np.testing.assert_allclose(b.log_weights.numpy(), -math.log(M), rtol=1e-14)
    b.validate()


# --------------------------------------------------------------------------- reweight


def test_reweight_equals_numpy_bayes(rng):
    B, N, M = 2, 3, 15
    w = rng.dirichlet(np.ones(M), size=(B, N))
    lik = rng.uniform(0.01, 2.0, (B, N, M))
    b = _belief(rng.normal(size=(B, N, M, 2)), w)
    out = reweight(b, torch.tensor(np.log(lik)))
    post = w * lik
    post /= post.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.exp(out.log_weights.numpy()), post, rtol=1e-10)
    torch.testing.assert_close(out.particles, b.particles)
    out.validate()


def test_reweight_extreme_log_likelihoods(rng):
    """Log-space: likelihoods of exp(-2000) do not underflow the update."""
    M = 5
    b = _belief(np.zeros((1, 1, M, 1)), np.ones((1, 1, M)))
    ll = torch.tensor([[[-2000.0, -2001.0, -2002.0, -2000.0, -3000.0]]], dtype=torch.float64)
    out = reweight(b, ll)
    ref = np.exp(ll.numpy() - ll.numpy().max())
    ref /= ref.sum()
    np.testing.assert_allclose(np.exp(out.log_weights.numpy()), ref, rtol=1e-10, atol=1e-300)


def test_reweight_in_float32_stays_normalised_under_log_likelihoods_of_thousands(rng):
    """Fast traffic under a sharp observer gives log-likelihoods of -1e3..-1e4: lw - logsumexp
    in float32 loses ~1e-4 to cancellation (two-way-v0 at 30 m/s failed validate() so);
    the update is normalised to float32's rounding, and still equals Bayes' rule."""
    B, N, M = 4, 3, 100
    w = rng.dirichlet(np.ones(M), size=(B, N))
    b = ParticleBelief(torch.tensor(rng.normal(size=(B, N, M, 3)), dtype=torch.float32),
                       torch.tensor(np.log(w), dtype=torch.float32))
    ll64 = -2900.0 - 300.0 * rng.random((B, N, M))
    out = reweight(b, torch.tensor(ll64, dtype=torch.float32))
    lse = torch.logsumexp(out.log_weights.double(), dim=-1)
    assert float(lse.abs().max()) < 2e-6
    out.validate()
    post = w * np.exp(ll64 - ll64.max(-1, keepdims=True))
    post /= post.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.exp(out.log_weights.double().numpy()), post, atol=2e-4)


def test_reweight_mask_and_impossible_rows(rng):
    B, N, M = 1, 3, 6
    w = rng.dirichlet(np.ones(M), size=(B, N))
    b = _belief(rng.normal(size=(B, N, M, 2)), w)
    ll = torch.tensor(rng.normal(size=(B, N, M)))
    ll[0, 2] = -math.inf  # no particle explains the observation
    mask = torch.tensor([[True, False, True]])
    out = reweight(b, ll, mask)
    torch.testing.assert_close(out.log_weights[0, 1], b.log_weights[0, 1])  # padding untouched
    torch.testing.assert_close(out.log_weights[0, 2], b.log_weights[0, 2])  # keeps prior
    post = w[0, 0] * np.exp(ll[0, 0].numpy())
    np.testing.assert_allclose(np.exp(out.log_weights[0, 0].numpy()), post / post.sum(), rtol=1e-10)
    assert torch.isfinite(out.log_weights).all()


# --------------------------------------------------------------------------- posterior moments


def test_posterior_mean_cov_vs_numpy(rng):
    B, N, M, D = 2, 2, 40, 3
    x = rng.normal(size=(B, N, M, D))
    w = rng.dirichlet(np.ones(M), size=(B, N))
    mean, cov = posterior_mean_cov(_belief(x, w))
    for b in range(B):
        for n in range(N):
            np.testing.assert_allclose(mean[b, n].numpy(), np.average(x[b, n], axis=0, weights=w[b, n]), rtol=1e-10)
            ref = np.cov(x[b, n], rowvar=False, aweights=w[b, n], bias=True)
            np.testing.assert_allclose(cov[b, n].numpy(), ref, rtol=1e-10, atol=1e-13)


# --------------------------------------------------------------------------- resampling


def _peaked_weights(rng, B, N, M, conc=0.05):
    return rng.dirichlet(np.ones(M) * conc, size=(B, N))


def test_systematic_resample_preserves_weighted_mean():
    rng = np.random.default_rng(5)
    B, N, M, D = 5, 20, 2000, 2
    x = rng.normal(size=(B, N, M, D)) * np.array([1.0, 3.0]) + np.array([0.5, -1.0])
    w = rng.dirichlet(np.ones(M) * 0.5, size=(B, N))
    b = _belief(x, w)
    new, did = systematic_resample(b, generator=torch.Generator().manual_seed(1), jitter_std=0.0, threshold=1.0)
    assert did.all()
    mean_w = (w[..., None] * x).sum(-2)
    var_w = (w[..., None] * (x - mean_w[..., None, :]) ** 2).sum(-2)
    se = np.sqrt(var_w / M)  # multinomial resampling error; systematic is smaller
    err = new.particles.numpy().mean(-2) - mean_w
    assert np.all(np.abs(err) < 4 * se)
    # aggregate over all rows: the errors average out (unbiased)
    assert abs((err / se).mean()) < 4 / math.sqrt(err.size)
    # uniform after resampling (exactness at float64 is tested separately)
    np.testing.assert_allclose(new.log_weights.numpy(), -math.log(M), rtol=1e-6)


def test_systematic_resample_counts_are_floor_or_ceil(rng):
    """Systematic resampling: particle i is copied floor(M w_i) or ceil(M w_i) times."""
    B, N, M = 3, 4, 50
    x = np.arange(M, dtype=np.float64)[None, None, :, None] + np.zeros((B, N, M, 1))
    w = _peaked_weights(rng, B, N, M, conc=0.3)
    new, _ = systematic_resample(_belief(x, w), generator=torch.Generator().manual_seed(2), threshold=1.0)
    idx = new.particles[..., 0].numpy().astype(int)
    for b in range(B):
        for n in range(N):
            counts = np.bincount(idx[b, n], minlength=M)
            assert counts.sum() == M
            mw = M * w[b, n]
            assert np.all((counts >= np.floor(mw) - 1e-9) & (counts <= np.ceil(mw) + 1e-9)), (counts, mw)


def test_systematic_resample_only_low_ess_rows(rng):
    B, N, M = 2, 3, 40
    x = rng.normal(size=(B, N, M, 2))
    w = np.ones((B, N, M))
    w[0, 1] = _peaked_weights(rng, 1, 1, M)[0, 0]
    w[1, 2] = _peaked_weights(rng, 1, 1, M)[0, 0]
    w[1, 0] = rng.uniform(0.8, 1.2, M)  # high ESS, not uniform
    b = _belief(x, w)
    wn = w / w.sum(-1, keepdims=True)
    ess = 1 / (wn**2).sum(-1)
    expect = ess < 0.5 * M
    assert expect.sum() == 2
    new, did = systematic_resample(b, generator=torch.Generator().manual_seed(3), jitter_std=0.05, threshold=0.5)
    np.testing.assert_array_equal(did.numpy(), expect)
    for bi in range(B):
        for n in range(N):
            if expect[bi, n]:
                np.testing.assert_allclose(new.log_weights[bi, n].numpy(), -math.log(M), rtol=1e-6)
                assert not torch.equal(new.particles[bi, n], b.particles[bi, n])
            else:
                torch.testing.assert_close(new.particles[bi, n], b.particles[bi, n], rtol=0, atol=0)
                torch.testing.assert_close(new.log_weights[bi, n], b.log_weights[bi, n], rtol=0, atol=0)
    new.validate()


def test_systematic_resample_mask_skips_padding(rng):
    M = 30
    w = _peaked_weights(rng, 1, 2, M)
    b = _belief(rng.normal(size=(1, 2, M, 2)), w)
    new, did = systematic_resample(b, threshold=1.0, mask=torch.tensor([[True, False]]))
    assert did.tolist() == [[True, False]]
    torch.testing.assert_close(new.log_weights[0, 1], b.log_weights[0, 1])


def test_systematic_resample_jitter_std():
    M = 4000
    x = np.zeros((1, 1, M, 2))
    w = np.ones((1, 1, M))
    w[..., 0] = 1e6  # ESS ~ 1: everything collapses onto particle 0
    b = _belief(x, w)
    new, did = systematic_resample(b, generator=torch.Generator().manual_seed(4),
                                   jitter_std=torch.tensor([0.1, 0.02], dtype=torch.float64), threshold=0.5)
    assert did.all()
    sd = new.particles[0, 0].numpy().std(0)
    np.testing.assert_allclose(sd, [0.1, 0.02], rtol=0.1)


@pytest.mark.parametrize("M", [7, 100])
def test_systematic_resample_uniform_weights_exact_float64(rng, M):
    b = _belief(rng.normal(size=(1, 1, M, 1)), _peaked_weights(rng, 1, 1, M))
    new, did = systematic_resample(b, threshold=1.0)
    assert did.all()
    np.testing.assert_allclose(torch.logsumexp(new.log_weights, -1).numpy(), 0.0, atol=1e-13)


# --------------------------------------------------------------------------- observation likelihood


def test_gaussian_log_pdf_2d_vs_numpy(rng, random_spd, ref_gauss_logpdf_2d):
    x = rng.normal(size=(10, 2))
    m = rng.normal(size=(10, 2))
    c = random_spd(rng, (10,), 2, "anisotropic")
    got = gaussian_log_pdf_2d(torch.tensor(x), torch.tensor(m), torch.tensor(c)).numpy()
    np.testing.assert_allclose(got, ref_gauss_logpdf_2d(x, m, c), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("B", [1, 3])
def test_observation_log_likelihood_vs_numpy_mixture(rng, random_spd, ref_gauss_logpdf_2d, B):
    N, M, K = 2, 5, 3
    logits = rng.normal(size=(B, N, M, K))
    log_p_hat = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    obs = rng.normal(size=(B, N, 2))
    means = rng.normal(size=(B, N, K, 2))
    covs = random_spd(rng, (B, N, K), 2, "generic")
    t = torch.tensor
    got = observation_log_likelihood(t(log_p_hat), t(obs), t(means), t(covs)).numpy()
    ref = np.zeros((B, N, M))
    for b in range(B):
        for n in range(N):
            dens = np.exp([ref_gauss_logpdf_2d(obs[b, n], means[b, n, k], covs[b, n, k]) for k in range(K)])
            for m in range(M):
                ref[b, n, m] = np.log((np.exp(log_p_hat[b, n, m]) * dens).sum())
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------- switch transition

def _weighted_rows(rng, B, N, M, D=3):
    p = torch.tensor(rng.normal(size=(B, N, M, D)))
    w = torch.tensor(rng.dirichlet(np.ones(M), size=(B, N)))
    return ParticleBelief(p, torch.log(w))


def test_rejuvenate_moves_exactly_rate_of_the_mass_to_prior_draws(rng):
    from torchprobe.belief import rejuvenate
    B, N, M, rate = 3, 4, 50, 0.1
    old = _weighted_rows(rng, B, N, M)
    mean, cov = torch.tensor([0.3, 0.5, 0.2], dtype=D64), torch.diag(torch.tensor([0.01, 0.04, 0.01], dtype=D64))
    new = rejuvenate(old, mean, cov, rate, generator=torch.Generator().manual_seed(0))
    w_old, w_new = old.log_weights.exp().numpy(), new.log_weights.exp().numpy()
    fresh = ~np.isclose(new.particles.numpy(), old.particles.numpy()).all(-1)  # (B, N, M)
    n = round(rate * M)
    assert (fresh.sum(-1) == n).all()
    np.testing.assert_allclose(w_new.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.where(fresh, w_new, 0).sum(-1), rate, atol=1e-12)
    np.testing.assert_allclose(w_new[fresh], rate / n, atol=1e-12)
    # the kept particles keep their relative weights, scaled to 1 - rate
    for b in range(B):
        for i in range(N):
            k = ~fresh[b, i]
            np.testing.assert_allclose(w_new[b, i, k], (1 - rate) * w_old[b, i, k] / w_old[b, i, k].sum(), atol=1e-12)


def test_rejuvenate_draws_from_the_prior(rng):
    """The replaced particles' sample moments match N(mean, cov) (a different estimator:
    numpy's mean / cov over many rows)."""
    from torchprobe.belief import rejuvenate
    old = _weighted_rows(rng, 1, 20000, 20)
    mean = torch.tensor([0.35, 0.45, 0.25], dtype=D64)
    cov = torch.tensor([[0.01, 0.004, 0.0], [0.004, 0.04, -0.002], [0.0, -0.002, 0.0025]], dtype=D64)
    new = rejuvenate(old, mean, cov, 0.1, generator=torch.Generator().manual_seed(1))
    fresh = ~np.isclose(new.particles.numpy(), old.particles.numpy()).all(-1)
    x = new.particles.numpy()[fresh]  # (20000 * 2, 3)
    se = np.sqrt(np.diag(cov.numpy()) / len(x))
    assert (np.abs(x.mean(0) - mean.numpy()) < 4 * se).all()
    np.testing.assert_allclose(np.cov(x.T), cov.numpy(), atol=4 * 0.04 * np.sqrt(2 / len(x)) + 1e-4)


def test_rejuvenate_rejects_a_rate_outside_0_1(rng):
    from torchprobe.belief import rejuvenate
    old = _weighted_rows(rng, 1, 1, 10)
    for rate in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="rate"):
            rejuvenate(old, torch.zeros(3, dtype=D64), torch.eye(3, dtype=D64), rate)


def test_rejuvenate_mask_and_zero_rate(rng):
    from torchprobe.belief import rejuvenate
    old = _weighted_rows(rng, 2, 3, 10)
    mean, cov = torch.zeros(3, dtype=D64), torch.eye(3, dtype=D64)
    same = rejuvenate(old, mean, cov, 0.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(same.particles, old.particles) and torch.equal(same.log_weights, old.log_weights)
    mask = torch.tensor([[True, False, True], [False, False, True]])
    new = rejuvenate(old, mean, cov, 0.2, generator=torch.Generator().manual_seed(0), mask=mask)
    assert torch.equal(new.particles[~mask], old.particles[~mask])
    assert torch.equal(new.log_weights[~mask], old.log_weights[~mask])
    assert not torch.equal(new.particles[mask], old.particles[mask])


# --------------------------------------------------------------------------- validation


def _unnormalised():
    return ParticleBelief(torch.rand(1, 2, 4, 3), torch.zeros(1, 2, 4))  # weights sum to 4


def test_kernels_refuse_unnormalised_weights():
    b = _unnormalised()
    for f in (effective_sample_size, posterior_mean_cov, systematic_resample):
        with pytest.raises(ValueError, match="log_weights: not normalised"):
            f(b)
    # unchecked, ESS would report 1/4 of a particle for four equal weights
    assert float(effective_sample_size(b, validate=False)[0, 0]) == pytest.approx(0.25)


def test_resample_refuses_all_weights_minus_inf():
    b = ParticleBelief(torch.rand(1, 1, 5, 3), torch.full((1, 1, 5), -math.inf))
    with pytest.raises(ValueError, match="log_weights: not normalised.*-inf"):
        systematic_resample(b)


def test_per_row_generators_draw_as_each_row_alone():
    # the runner's batched draws: row b from generators[b] equals row b resampled or
    # transitioned on its own with that generator, bit for bit
    g0 = torch.Generator().manual_seed(0)
    B, N, M = 4, 3, 16
    x = torch.randn(B, N, M, 3, generator=g0, dtype=D64)
    lw = torch.log_softmax(torch.randn(B, N, M, generator=g0, dtype=D64), dim=-1)
    b = ParticleBelief(x, lw)
    mask = torch.rand(B, N, generator=g0) < 0.7
    mean, cov = torch.full((3,), 0.4, dtype=D64), 0.01 * torch.eye(3, dtype=D64)

    def gens():
        return [torch.Generator().manual_seed(100 + i) for i in range(B)]

    batched, did = systematic_resample(b, generator=gens(), jitter_std=0.05, threshold=1.0, mask=mask)
    moved = rejuvenate(b, mean, cov, 0.2, gens(), mask)
    for i, (g1, g2) in enumerate(zip(gens(), gens())):
        row = ParticleBelief(x[i:i + 1], lw[i:i + 1])
        one, did1 = systematic_resample(row, generator=g1, jitter_std=0.05, threshold=1.0, mask=mask[i:i + 1])
        assert torch.equal(one.particles, batched.particles[i:i + 1]) and torch.equal(did1, did[i:i + 1])
        assert torch.equal(one.log_weights, batched.log_weights[i:i + 1])
        alone = rejuvenate(row, mean, cov, 0.2, g2, mask[i:i + 1])
        assert torch.equal(alone.particles, moved.particles[i:i + 1])
        assert torch.equal(alone.log_weights, moved.log_weights[i:i + 1])
    with pytest.raises(ValueError, match="generator"):
        systematic_resample(b, generator=gens()[:2], threshold=1.0)
