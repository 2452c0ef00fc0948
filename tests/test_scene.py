"""prepare_scene's native path (torchprobe/native/prepare.cpp) against its torch code:
every precomputed tensor, with and without a belief, padding agents included, and a
plan from either equal."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from torchprobe import native
from torchprobe.config import PlannerConfig
from torchprobe.planner import Planner
from torchprobe.scene import prepare_scene
from torchprobe.synthetic import random_scene
from torchprobe.types import GaussianMixture

pytestmark = pytest.mark.skipif(native.load() is None, reason="native kernels unavailable")


def _scenes(dtype):
    for seed, (T, M) in enumerate([(25, 40), (1, 5), (2, 7), (12, 1)]):
        s = random_scene(3, num_agents=3, num_modes=3, horizon=T, num_particles=M, dtype=dtype, seed=seed)
        p = s.prediction
        mask = p.mask.clone()
        mask[1, 2] = False  # a padding agent with garbage the sanitizing replaces
        means = p.means.clone()
        means[1, 2] = float("nan")
        yield dataclasses.replace(s, prediction=GaussianMixture(means, p.covs, p.probs, mask))


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("with_belief", [True, False])
def test_native_prepare_equals_the_torch_code(dtype, tol, with_belief):
    oc = PlannerConfig(name="probing" if with_belief else "no_probing").effective_objective()
    for s in _scenes(dtype):
        b, a = (s.belief, s.agents) if with_belief else (None, None)
        ref = prepare_scene(s.ego, s.reference, s.prediction, oc, b, a, validate=False)
        nat = prepare_scene(s.ego, s.reference, s.prediction, oc, b, a, validate=False, native=True)
        for name in ("prec", "bures2", "static_logits"):
            x, y = getattr(nat, name), getattr(ref, name)
            assert (x is None) == (y is None), name
            if y is not None:
                assert x.shape == y.shape and torch.allclose(x, y, rtol=tol, atol=tol), name
        for x, y in zip(nat.prediction.__dict__.values(), ref.prediction.__dict__.values()):
            assert torch.equal(x, y)
        if with_belief:
            for x, y in zip(nat.info_static, ref.info_static):
                assert x.shape == y.shape and torch.allclose(x, y, rtol=tol, atol=tol)
        else:
            assert nat.info_static is None and nat.particles is None


def test_plans_from_either_preparation_agree(monkeypatch):
    import torchprobe.planner.adam as adam

    s = random_scene(2, num_agents=3, num_modes=3, horizon=25, num_particles=30, dtype=torch.float64, seed=4)
    args = (s.ego, s.reference, s.prediction, s.belief, s.agents)
    a = Planner(PlannerConfig(name="probing", iterations=10)).plan(*args)
    real = adam.prepare_scene
    monkeypatch.setattr(adam, "prepare_scene", lambda *x, **k: real(*x, **{**k, "native": False}))
    b = Planner(PlannerConfig(name="probing", iterations=10)).plan(*args)
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)
