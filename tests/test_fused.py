"""The fused kernels equal the plain-torch reference implementations, in value and
gradient, and pass gradcheck."""
import pytest
import torch

import torchprobe.native

from torchprobe.barrier import barrier_terms, precision_2x2
from torchprobe.config import ObjectiveConfig
from torchprobe.fused import particle_kl, safety_barrier
from torchprobe.information import info_gain
from torchprobe.risk import ego_covariance, mode_bures_sq, mode_risk
from torchprobe.synthetic import random_scene


def _inputs(B=3, N=2, K=3, T=6, M=7, seed=0):
    s = random_scene(B, num_agents=N, num_modes=K, horizon=T, num_particles=M, seed=seed, dtype=torch.float64)
    p = s.prediction
    g = torch.Generator().manual_seed(seed)
    ego = (s.reference[:, 1:, :2] + torch.randn(B, T, 2, generator=g, dtype=torch.float64)).requires_grad_(True)
    bures2 = mode_bures_sq(ego_covariance(T, 0.1, 0.5, 0.2, dtype=torch.float64), p.covs)
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[0, -1] = False
    return s, p, ego, bures2, mask


def _kernel(native: bool) -> bool:
    """The torch kernel, or the C++ one (built here if need be: torchprobe.native)."""
    return torchprobe.native.resolve("native") if native else False


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("risk_on_plan", [True, False])
def test_safety_barrier_matches_reference(risk_on_plan, native):
    nat = _kernel(native)
    s, p, ego, bures2, mask = _inputs()
    prec = precision_2x2(p.covs)
    rpos = None if risk_on_plan else s.reference[:, 1:, :2]
    cost, risk = safety_barrier(ego, rpos, p.means, prec, bures2, p.probs, mask, 0.25, 4.0, 1.0, native=nat)
    ref_risk = mode_risk(ego if risk_on_plan else rpos, p.means, p.probs, bures2, 0.25)
    ref = barrier_terms(ego, p.means, prec, ref_risk, mask, 4.0, 1.0).sum(dim=(1, 2, 3))
    torch.testing.assert_close(cost, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(risk, ref_risk.detach(), rtol=1e-12, atol=1e-12)
    w = torch.randn(cost.shape, dtype=torch.float64)
    (g,) = torch.autograd.grad((cost * w).sum(), ego)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), ego)
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda x: safety_barrier(x, rpos, p.means, prec, bures2, p.probs, mask, 0.25, 4.0, 1.0, native=nat)[0], (ego,))


@pytest.mark.parametrize("native", [False, True])
def test_particle_kl_matches_info_gain(native):
    nat = _kernel(native)
    s, p, ego, _, _ = _inputs(M=11)
    B, N, K = p.probs.shape
    M = s.belief.num_particles
    g = torch.Generator().manual_seed(1)
    static = torch.randn(B, N, K, M, generator=g, dtype=torch.float64) * 2
    phi = torch.rand(B, N, 1, M, generator=g, dtype=torch.float64)
    lw = torch.log_softmax(torch.randn(B, N, M, generator=g, dtype=torch.float64), -1)
    w = lw.exp()
    S, C = (w[:, :, None] * static).sum(-1), (w[:, :, None] * phi).sum(-1)
    dist = (torch.rand(B, N, K, generator=g, dtype=torch.float64) * 20).requires_grad_(True)
    kl = particle_kl(dist, static, phi, lw, S, C, native=nat)
    ref = info_gain(torch.log_softmax(static + phi * dist[..., None], dim=-2), lw, particle_dim=-1)
    torch.testing.assert_close(kl, ref, rtol=1e-10, atol=1e-10)
    wts = torch.randn(kl.shape, dtype=torch.float64)
    (gk,) = torch.autograd.grad((kl * wts).sum(), dist)
    (gr,) = torch.autograd.grad((ref * wts).sum(), dist)
    torch.testing.assert_close(gk, gr, rtol=1e-9, atol=1e-11)
    assert torch.autograd.gradcheck(lambda d: particle_kl(d, static, phi, lw, S, C, native=nat), (dist,))


def test_fused_under_torch_func_grad():
    s, p, ego, bures2, mask = _inputs()
    prec = precision_2x2(p.covs)

    def f(x):
        return safety_barrier(x, None, p.means, prec, bures2, p.probs, mask, 0.25, 4.0, 1.0)[0].sum()

    g = torch.func.grad(f)(ego.detach())
    (g_ref,) = torch.autograd.grad(f(ego), ego)
    torch.testing.assert_close(g, g_ref)
