"""Information gain (DESIGN.md item 8) vs quadrature, and the risk cutoff."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from torchprobe import (AgentReference, EgoState, GaussianMixture, InfoConfig, Objective, ObjectiveConfig,
                        ParticleBelief, agent_info, boltzmann_log_likelihood, expected_info_gain, info_gain,
                        prepare_scene, risk_cutoff_mask, rollout)


def np_log_softmax(x, axis=-1):
    m = np.max(x, axis=axis, keepdims=True)
    return x - m - np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))


# 1-D belief b = N(0, 1); p̂_k(φ) = softmax_k(log p_k + λ φ R_k)
CASES = [
    dict(p=[0.5, 0.3, 0.2], R=[1.0, -0.5, 2.0], lam=1.0),
    dict(p=[0.2, 0.2, 0.6], R=[3.0, 0.0, -3.0], lam=0.5),
    dict(p=[0.7, 0.2, 0.1], R=[-1.0, 4.0, 0.5], lam=2.0),
    dict(p=[0.45, 0.55], R=[0.2, -0.1], lam=0.3),  # weakly informative
]


def _log_p_hat(phi, case):
    logits = np.log(np.asarray(case["p"]))[None, :] + case["lam"] * phi[:, None] * np.asarray(case["R"])[None, :]
    return np_log_softmax(logits)


def _quadrature(case):
    phi = np.linspace(-12.0, 12.0, 48001)
    b = np.exp(-0.5 * phi**2) / math.sqrt(2 * math.pi)
    lp = _log_p_hat(phi, case)  # (G, K)
    ph = np.exp(lp)
    Z = np.trapezoid(b[:, None] * ph, phi, axis=0)  # P(k)
    E_logp = np.trapezoid(b[:, None] * lp, phi, axis=0)
    kl = np.log(Z) - E_logp  # KL(b || b'_k)
    E_plogp = np.trapezoid(b[:, None] * ph * lp, phi, axis=0)
    eig = E_plogp - Z * np.log(Z)  # P(k) KL(b'_k || b)
    return kl, eig


M_MC = 200_000


@pytest.fixture(scope="module")
def prior_samples():
    return np.random.default_rng(2024).standard_normal(M_MC)


@pytest.mark.parametrize("case", CASES)
def test_info_gain_vs_quadrature(case, prior_samples):
    phi = prior_samples
    lp = _log_p_hat(phi, case)
    got = info_gain(torch.tensor(lp)).numpy()
    ref, _ = _quadrature(case)
    # delta-method standard error of log(mean p̂) - mean(log p̂)
    ph = np.exp(lp)
    Zh = ph.mean(0)
    se = (ph / Zh - lp).std(0) / math.sqrt(len(phi))
    assert np.all(ref > 0)
    np.testing.assert_array_less(np.abs(got - ref), 5 * se + 1e-7)


@pytest.mark.parametrize("case", CASES)
def test_expected_info_gain_vs_quadrature(case, prior_samples):
    phi = prior_samples
    lp = _log_p_hat(phi, case)
    got = expected_info_gain(torch.tensor(lp)).numpy()
    _, ref = _quadrature(case)
    ph = np.exp(lp)
    Zh = ph.mean(0)
    se = (ph * lp - (np.log(Zh) + 1) * ph).std(0) / math.sqrt(len(phi))
    np.testing.assert_array_less(np.abs(got - ref), 5 * se + 1e-7)


@pytest.mark.parametrize("case", CASES)
def test_expected_info_gain_sums_to_mutual_information(case, prior_samples):
    """Σ_k of the per-mode summands is I(k; φ) = H(k) - E_b H(k | φ)."""
    phi = prior_samples[:5000]
    lp = _log_p_hat(phi, case)
    ph = np.exp(lp)
    Zh = ph.mean(0)
    H_k = -(Zh * np.log(Zh)).sum()
    H_cond = -(ph * lp).sum(-1).mean()
    got = expected_info_gain(torch.tensor(lp), torch.zeros(len(phi), dtype=torch.float64)).numpy()
    assert got.sum() == pytest.approx(H_k - H_cond, rel=1e-9, abs=1e-12)


def test_info_gain_prior_samples_not_double_weighted(prior_samples):
    """The paper's formula weights by the prior density again; the estimator must not."""
    case = CASES[0]
    phi = prior_samples[:20000]
    lp = _log_p_hat(phi, case)
    got = info_gain(torch.tensor(lp)).numpy()
    b = np.exp(-0.5 * phi**2)
    w = b / b.sum()  # the biased, double-weighted version
    biased = np.log((w[:, None] * np.exp(lp)).sum(0)) - (w[:, None] * lp).sum(0)
    ref, _ = _quadrature(case)
    assert np.max(np.abs(got - ref)) < 0.5 * np.max(np.abs(biased - ref))


def _random_ll(rng, shape_m_k):
    return np_log_softmax(rng.normal(0, 2, shape_m_k))


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
def test_weighted_equals_duplicated(rng, fn):
    counts = np.array([1, 3, 2, 1, 4, 2])
    ll = _random_ll(rng, (2, 3, len(counts), 4))  # (B, N, M, K)
    dup = np.repeat(ll, counts, axis=-2)
    a = fn(torch.tensor(dup)).numpy()
    lw = np.broadcast_to(np.log(counts), ll.shape[:-1]).copy()
    b = fn(torch.tensor(ll), torch.tensor(lw)).numpy()  # unnormalised log-weights are normalised inside
    c = fn(torch.tensor(ll), torch.tensor(lw - np.log(counts.sum()))).numpy()
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(c, a, rtol=1e-10, atol=1e-12)


def test_uniform_weights_any_normalisation(rng):
    ll = torch.tensor(_random_ll(rng, (3, 9, 3)))
    lw = torch.full((3, 9), -math.log(9), dtype=torch.float64)
    torch.testing.assert_close(info_gain(ll, lw), info_gain(ll, torch.zeros(3, 9, dtype=torch.float64)),
                               rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(expected_info_gain(ll, lw), expected_info_gain(ll, torch.zeros(3, 9, dtype=torch.float64)),
                               rtol=1e-12, atol=1e-13)


def test_info_gain_direct_formula(rng):
    ll = _random_ll(rng, (4, 11, 3))
    w = rng.dirichlet(np.ones(11), size=4)
    got = info_gain(torch.tensor(ll), torch.tensor(np.log(w))).numpy()
    ref = np.log((w[..., None] * np.exp(ll)).sum(-2)) - (w[..., None] * ll).sum(-2)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    got_e = expected_info_gain(torch.tensor(ll), torch.tensor(np.log(w))).numpy()
    Z = (w[..., None] * np.exp(ll)).sum(-2)
    post = w[..., None] * np.exp(ll) / Z[..., None, :]
    ref_e = Z * (post * np.log(post / w[..., None])).sum(-2)
    np.testing.assert_allclose(got_e, ref_e, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
def test_non_negative(rng, fn):
    ll = _random_ll(rng, (50, 20, 4))
    lw = np.log(rng.dirichlet(np.ones(20), size=50))
    assert torch.all(fn(torch.tensor(ll)) >= -1e-12)
    assert torch.all(fn(torch.tensor(ll), torch.tensor(lw)) >= -1e-12)


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
@pytest.mark.parametrize("weights", ["default", "explicit"])
def test_flat_likelihood_gives_zero_gain(rng, fn, weights):
    """A likelihood that does not depend on φ teaches nothing: exactly 0 up to float64
    rounding (and never negative), with the default uniform weights as with explicit ones."""
    M = 20
    flat = torch.tensor(np.broadcast_to(_random_ll(rng, (1, 4)), (M, 4)).copy())
    lw = None if weights == "default" else torch.zeros(M, dtype=torch.float64)
    out = fn(flat, lw)
    np.testing.assert_allclose(out.numpy(), 0.0, atol=1e-12)


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
@pytest.mark.parametrize("M", [6, 13, 100, 5000])
def test_default_uniform_weights_exact_in_float64(rng, fn, M):
    """log_weights=None must mean exactly uniform weights 1/M at float64 precision
    (same as passing normalised uniform log-weights)."""
    ll = torch.tensor(_random_ll(rng, (2, M, 3)))
    lw = torch.full((2, M), -math.log(M), dtype=torch.float64)
    torch.testing.assert_close(fn(ll), fn(ll, lw), rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
def test_minus_inf_mode_gives_zero_and_no_nan_gradient(rng, fn):
    B, N, M, K, D = 2, 2, 6, 3, 3
    feats = torch.tensor(rng.normal(0, 3, (B, N, K, D)), requires_grad=True)
    parts = torch.tensor(rng.normal(0.4, 0.3, (B, N, M, D)), requires_grad=True)
    probs = torch.tensor([0.5, 0.0, 0.5], dtype=torch.float64).expand(B, N, K)
    lw = torch.tensor(np.log(rng.dirichlet(np.ones(M), size=(B, N))), requires_grad=True)
    ll = boltzmann_log_likelihood(feats, parts, probs, 0.7)
    assert torch.isneginf(ll[..., 1]).all()
    out = fn(ll, lw)
    assert torch.all(out[..., 1] == 0)
    assert torch.isfinite(out).all()
    # other modes are computed as if the impossible mode were not there
    ll_ok = boltzmann_log_likelihood(feats[:, :, [0, 2]], parts, probs[:, :, [0, 2]], 0.7)
    torch.testing.assert_close(out[..., [0, 2]], fn(ll_ok, lw))
    out.sum().backward()
    for g in (feats.grad, parts.grad, lw.grad):
        assert torch.isfinite(g).all()
    assert feats.grad[:, :, 1].abs().sum() == 0


@pytest.mark.parametrize("fn", [info_gain, expected_info_gain])
@pytest.mark.parametrize("weighted", [False, True])
def test_gradcheck(rng, fn, weighted):
    ll = torch.tensor(_random_ll(rng, (2, 5, 3)), requires_grad=True)
    if weighted:
        lw = torch.tensor(rng.normal(size=(2, 5)), requires_grad=True)
        assert torch.autograd.gradcheck(fn, (ll, lw), eps=1e-6, atol=1e-6)
    else:
        assert torch.autograd.gradcheck(fn, (ll,), eps=1e-6, atol=1e-6)


# --------------------------------------------------------------------------- cutoff


def test_risk_cutoff_mask_unit():
    probs = torch.tensor([[[0.5, 0.3, 0.2]]], dtype=torch.float64)
    # r / p: mode 0 peaks at 1.9 (close), mode 1 at 1.2, mode 2 at 1.45
    ratio = torch.tensor([[[[1.1, 1.9, 1.0], [1.2, 1.1, 1.0], [1.45, 1.0, 1.0]]]], dtype=torch.float64)
    risk = probs[..., None] * ratio
    torch.testing.assert_close(risk_cutoff_mask(risk, probs, 1.5, "per_mode"), torch.tensor([[[False, True, True]]]))
    assert risk_cutoff_mask(risk, probs, 5.0, "raw").all()
    torch.testing.assert_close(risk_cutoff_mask(risk, probs, 0.4, "raw"), torch.tensor([[[False, True, True]]]))
    with pytest.raises(ValueError, match="tau_scale"):
        risk_cutoff_mask(risk, probs, 1.5, "nope")


def test_agent_info_unit():
    per_mode = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]], dtype=torch.float64)
    allowed = torch.tensor([[[True, False, True], [True, True, True]]])
    mask = torch.tensor([[True, False]])
    torch.testing.assert_close(agent_info(per_mode, allowed, mask), torch.tensor([[4.0 / 3.0, 0.0]], dtype=torch.float64))


def _np_kl_per_mode(particles, log_w, feats, probs, lam):
    """numpy: (1/·) KL(b || b'_k) for one agent with particles (M, D), weights, features (K, D)."""
    ll = np_log_softmax(np.log(probs)[None, :] + lam * particles @ feats.T)
    w = np.exp(log_w)
    return np.log((w[:, None] * np.exp(ll)).sum(0)) - (w[:, None] * ll).sum(0)


def _probe_scene(T=10, dtype=torch.float64):
    """One agent, 3 modes; mode 0's mean sits exactly on the ego's plan (zero controls),
    modes 1, 2 are ~30 m away. Returns (ego, reference, prediction, belief, agents, controls)."""
    g = torch.Generator().manual_seed(7)
    state0 = torch.tensor([[0.0, 0.0, 0.0, 8.0]], dtype=dtype)
    controls = torch.zeros(1, T, 2, dtype=dtype)
    ego_pos = rollout(state0, controls, 0.1)[:, 1:, :2]  # (1, T, 2)
    means = torch.stack([ego_pos[0], ego_pos[0] + torch.tensor([5.0, 30.0], dtype=dtype),
                         ego_pos[0] + torch.tensor([-20.0, 25.0], dtype=dtype)])[None, None]  # (1, 1, 3, T, 2)
    ego_sd2 = 0.5**2 + (0.2 * 0.1 * torch.arange(1, T + 1, dtype=dtype)) ** 2
    covs = (ego_sd2[:, None, None] * torch.eye(2, dtype=dtype)).expand(1, 1, 3, T, 2, 2).clone()
    probs = torch.tensor([[[0.3, 0.4, 0.3]]], dtype=dtype)
    pred = GaussianMixture(means, covs, probs, torch.ones(1, 1, dtype=torch.bool))
    M = 64
    parts = torch.tensor([0.35, 0.45, 0.25], dtype=dtype) + 0.3 * torch.randn(1, 1, M, 3, generator=g, dtype=dtype)
    belief = ParticleBelief(parts, torch.full((1, 1, M), -math.log(M), dtype=dtype))
    agents = AgentReference(torch.full((1, 1), 8.0, dtype=dtype), means[:, :, 0].clone())
    reference = rollout(state0, controls, 0.1)
    return EgoState(state0), reference, pred, belief, agents, controls


def _run_info(cfg, scene):
    ego, ref, pred, belief, agents, controls = scene
    prepared = prepare_scene(ego, ref, pred, cfg, belief, agents)
    out = Objective.from_config(cfg)(prepared, controls)
    return out


def test_cutoff_fires_with_default_per_mode_scale():
    scene = _probe_scene()
    cfg = ObjectiveConfig(horizon=10)
    assert cfg.info.tau_scale == "per_mode" and cfg.info.tau == 1.5
    out = _run_info(cfg, scene)
    allowed = out.evaluation.diagnostics["probe_allowed"]
    torch.testing.assert_close(allowed, torch.tensor([[[False, True, True]]]))
    # independent numpy value of each mode's KL (features from the plan, DESIGN items 6-8)
    _, _, pred, belief, agents, _ = scene
    m = pred.means[0, 0].numpy()
    ego_pos = scene[0].state.new_tensor(m[0])  # plan == mode 0 mean
    T = m.shape[1]
    step = np.linalg.norm(np.diff(m, axis=-2), axis=-1) / 0.1
    sp = np.concatenate([step[:, :1], step], -1)
    f_speed = -np.abs(sp - 8.0).sum(-1)
    cap = cfg.behaviour.distance_cap
    f_dist = (cap * np.tanh(np.linalg.norm(m - ego_pos.numpy()[None], axis=-1) / cap)).sum(-1)
    f_lane = -np.sqrt(((m - m[0][None]) ** 2).sum(-1) + 1e-12).sum(-1)
    feats = np.stack([f_speed, f_dist, f_lane], -1)
    kl = _np_kl_per_mode(belief.particles[0, 0].numpy(), belief.log_weights[0, 0].numpy(), feats,
                         pred.probs[0, 0].numpy(), cfg.behaviour.rationality)
    assert np.all(kl > 1e-6) and T == 10
    info = out.evaluation.diagnostics["info_per_agent"][0, 0].item()
    assert info == pytest.approx((kl[1] + kl[2]) / 3, rel=1e-6)
    assert out.terms["information"][0].item() == pytest.approx(-(kl[1] + kl[2]) / 3, rel=1e-6)
    # with the paper's raw scale and τ = 5 the cutoff never fires: all three modes count
    raw = dataclasses.replace(cfg, info=InfoConfig(tau=5.0, tau_scale="raw"))
    out_raw = _run_info(raw, scene)
    assert out_raw.evaluation.diagnostics["probe_allowed"].all()
    assert out_raw.evaluation.diagnostics["info_per_agent"][0, 0].item() == pytest.approx(kl.sum() / 3, rel=1e-6)


def test_raw_tau5_never_fires_on_random_scenes():
    """Even with the ego sitting on every agent's mode 0 (the highest risk possible,
    r = 2 p_k), the paper's raw τ = 5 never blocks probing; per_mode τ = 1.5 blocks
    exactly those modes."""
    from torchprobe.synthetic import random_scene
    B, T = 8, 25
    s = random_scene(B, horizon=T, num_particles=16, dtype=torch.float64, seed=3)
    controls = 0.3 * torch.randn(B, T, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ego_pos = rollout(s.ego.state, controls, 0.1)[:, 1:, :2]
    p = s.prediction
    means = p.means.clone()
    means[:, :, 0] = ego_pos[:, None]
    covs = p.covs.clone()
    cfg0 = ObjectiveConfig()
    ego_var = cfg0.risk.ego_sigma0**2 + (cfg0.risk.ego_sigma_growth * 0.1 * torch.arange(1, T + 1)) ** 2
    covs[:, :, 0] = ego_var.to(torch.float64)[:, None, None] * torch.eye(2, dtype=torch.float64)
    pred = GaussianMixture(means, covs, p.probs, p.mask)
    raw = dataclasses.replace(cfg0, info=InfoConfig(tau=5.0, tau_scale="raw"))
    out = Objective.from_config(raw)(prepare_scene(s.ego, s.reference, pred, raw, s.belief, s.agents), controls)
    assert out.evaluation.diagnostics["probe_allowed"].all()
    risk = out.evaluation.risk
    assert torch.all(risk <= 2.0)
    torch.testing.assert_close(risk[:, :, 0], 2 * p.probs[:, :, 0, None].expand_as(risk[:, :, 0]), rtol=1e-6, atol=0)
    out = Objective.from_config(cfg0)(prepare_scene(s.ego, s.reference, pred, cfg0, s.belief, s.agents), controls)
    allowed = out.evaluation.diagnostics["probe_allowed"]
    assert not allowed[:, :, 0].any()


def test_expected_variant_sums_modes(rng):
    scene = _probe_scene()
    cfg = ObjectiveConfig(horizon=10, info=InfoConfig(variant="expected", tau=5.0, tau_scale="raw"))
    out = _run_info(cfg, scene)
    info = out.evaluation.diagnostics["info_per_agent"][0, 0].item()
    # independent: mutual information between mode and φ from the same features
    _, _, pred, belief, _, _ = scene
    cap = cfg.behaviour.distance_cap
    ll = np.asarray(torch.log_softmax(
        prepare_scene(scene[0], scene[1], scene[2], cfg, scene[3], scene[4]).static_logits.transpose(-1, -2)
        + cfg.behaviour.rationality * belief.particles[..., 1:2]
        * torch.tensor(cap * np.tanh(np.linalg.norm(pred.means[0, 0].numpy() - pred.means[0, 0, 0].numpy()[None],
                                                   axis=-1) / cap).sum(-1)), -1)[0, 0])
    w = np.exp(belief.log_weights[0, 0].numpy())
    Z = (w[:, None] * np.exp(ll)).sum(0)
    mi = -(Z * np.log(Z)).sum() + (w[:, None] * np.exp(ll) * ll).sum()
    assert info == pytest.approx(mi, rel=1e-6)
