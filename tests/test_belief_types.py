"""The types belief (torchprobe/belief_types.py) against written-out references:
the transition on a case small enough to do by hand, and the type masses
against a discrete hidden-Markov forward recursion."""
import math

import numpy as np
import pytest
import torch

from torchprobe.belief import reweight
from torchprobe.belief_types import (FRESH_SHARE, init_type_belief, resample_within_types, switch_types,
                                     type_probabilities)
from torchprobe.types import ParticleBelief

MEANS = torch.tensor([[0.5, 0.3, 0.3], [0.2, 0.6, 0.2]], dtype=torch.float64)
PROBS = torch.tensor([0.5, 0.5], dtype=torch.float64)


def test_init_draws_each_set_from_its_type():
    g = torch.Generator().manual_seed(0)
    b = init_type_belief(MEANS, 0.05, torch.tensor([0.3, 0.7], dtype=torch.float64), 2, 3, 4000, generator=g)
    b.validate()
    assert b.particles.shape == (2, 3, 4000, 3)
    sets = b.particles.reshape(2, 3, 2, 2000, 3)
    assert torch.allclose(sets.mean(3), MEANS.expand(2, 3, 2, 3), atol=0.006)  # 5 sigma of the MC mean
    assert torch.allclose(sets.std(3), torch.full((2, 3, 2, 3), 0.05, dtype=torch.float64), rtol=0.05)
    assert torch.allclose(type_probabilities(b, 2), torch.tensor([0.3, 0.7], dtype=torch.float64).expand(2, 3, 2))
    with pytest.raises(ValueError, match="num_particles"):
        init_type_belief(MEANS, 0.05, PROBS, 1, 1, 5)


def test_switch_by_hand_two_types_two_particles_each():
    """M = 4 (two a type), rate r: one particle of each set is redrawn (FRESH_SHARE
    rounds up to one). Written out: π'_c = (1 - r) π_c + r q_c; in set c the kept
    particle carries (1 - r) π_c, the fresh one r q_c, and its φ is a draw of type c."""
    lw = torch.log(torch.tensor([[[0.6, 0.2, 0.15, 0.05]]], dtype=torch.float64))
    parts = torch.tensor([[[[0.51, 0.31, 0.29], [0.52, 0.28, 0.31], [0.22, 0.58, 0.21], [0.21, 0.62, 0.19]]]],
                         dtype=torch.float64)
    q = torch.tensor([0.4, 0.6], dtype=torch.float64)
    r = 0.1
    out = switch_types(ParticleBelief(parts, lw), MEANS, 1e-9, q, r, generator=torch.Generator().manual_seed(3))
    w = out.log_weights.exp()[0, 0]
    pi = torch.tensor([0.8, 0.2], dtype=torch.float64)
    assert torch.allclose(type_probabilities(out, 2)[0, 0], (1 - r) * pi + r * q)
    for c in range(2):
        ws, ps = w[2 * c:2 * c + 2], out.particles[0, 0, 2 * c:2 * c + 2]
        fresh = int(torch.isclose(ps, MEANS[c], atol=1e-6).all(-1).nonzero())  # the redrawn one sits at the mean
        kept = 1 - fresh
        assert ws[fresh] == pytest.approx(r * float(q[c]))
        assert ws[kept] == pytest.approx((1 - r) * float(pi[c]))  # the whole set's posterior mass
        assert torch.equal(ps[kept], parts[0, 0, 2 * c + kept])


def test_switch_rejects_bad_rates_and_leaves_masked_rows():
    b = init_type_belief(MEANS, 0.05, PROBS, 2, 1, 20, generator=torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match="rate"):
        switch_types(b, MEANS, 0.05, PROBS, 1.0)
    out = switch_types(b, MEANS, 0.05, PROBS, 0.2, mask=torch.tensor([[True], [False]]))
    assert torch.equal(out.particles[1], b.particles[1]) and torch.equal(out.log_weights[1], b.log_weights[1])
    assert not torch.equal(out.particles[0], b.particles[0])
    # in the transitioned row, round(FRESH_SHARE * 10) = 1 particle of each set of 10 is redrawn
    changed = (out.particles[0, 0] != b.particles[0, 0]).any(-1).reshape(2, 10).sum(-1)
    assert changed.tolist() == [round(FRESH_SHARE * 10)] * 2


def _hmm_forward(lik: np.ndarray, rate: float, q: np.ndarray, pi0: np.ndarray) -> np.ndarray:
    """Discrete forward recursion over the type alone: predict with the switch
    chain, multiply by the type likelihood, normalise. lik (S, C) -> π (S, C)."""
    pi, out = pi0.copy(), []
    P = (1 - rate) * np.eye(len(q)) + rate * q[None, :]  # row: from, column: to
    for ell in lik:
        pi = pi @ P
        pi = pi * ell
        pi = pi / pi.sum()
        out.append(pi)
    return np.array(out)


def test_type_masses_follow_the_discrete_hmm_through_switches_and_resampling():
    """Particles exactly at the types' means (std 0) and a likelihood that depends only
    on the type: the filter's type masses must equal the hidden-Markov forward
    recursion, with resampling (jitter 0) in between, including steps where a type's
    mass falls to 1e-5 and comes back."""
    rng = np.random.default_rng(0)
    S, r = 60, 0.02
    truth = np.r_[np.zeros(30, int), np.ones(30, int)]  # the driver switches at step 30
    lik = np.where(np.arange(2)[None, :] == truth[:, None], 1.0, 0.25) * rng.uniform(0.5, 1.0, (S, 1))
    lik[10:15] = np.where(np.arange(2)[None, :] == 0, 1.0, 1e-3)  # strong evidence: type 1 nearly ruled out
    q = np.array([0.5, 0.5])
    b = init_type_belief(MEANS, 0.0, torch.tensor(q), 1, 1, 20, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    ours = []
    for s in range(S):
        b = switch_types(b, MEANS, 0.0, torch.tensor(q), r, generator=g)
        is1 = (b.particles[..., 1] > 0.45).to(torch.float64)  # type 1 (defensive) sits at φ₂ = 0.6
        ll = torch.log(torch.tensor(lik[s, 0]) * (1 - is1) + torch.tensor(lik[s, 1]) * is1)
        b = reweight(b, ll)
        b, _ = resample_within_types(b, 2, generator=g, threshold=0.9)
        ours.append(type_probabilities(b, 2)[0, 0].numpy())
    ref = _hmm_forward(lik, r, q, q)
    assert np.abs(np.array(ours) - ref).max() < 1e-10
    assert ref[14, 1] < 1e-4 and ref[-1, 1] > 0.9  # the case did rule type 1 out and bring it back


def test_resample_within_types_keeps_masses_and_every_set():
    g = torch.Generator().manual_seed(2)
    b = init_type_belief(MEANS, 0.05, PROBS, 3, 2, 40, generator=g)
    ll = torch.randn(3, 2, 40, generator=g, dtype=torch.float64) * 4
    ll[..., :20] -= 30.0  # type 0 nearly ruled out: a plain resample would keep none of it
    post = reweight(b, ll)
    out, did = resample_within_types(post, 2, generator=g, threshold=1.0)
    assert did.all()
    assert torch.allclose(type_probabilities(out, 2), type_probabilities(post, 2))
    # each set resampled from itself: type-0 particles stay near type 0's mean
    assert (out.particles[..., :20, 0] > 0.35).all() and (out.particles[..., 20:, 1] > 0.45).all()
    within = out.log_weights.reshape(3, 2, 2, 20) - torch.log(type_probabilities(out, 2))[..., None]
    assert torch.allclose(within, torch.full_like(within, -math.log(20)))
