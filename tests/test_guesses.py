"""Initial guesses (planner/guesses.py): the reference guess recovers the controls a
reference was rolled out from, stays inside the bounds and is per candidate."""
from __future__ import annotations

import math

import pytest
import torch

from torchprobe.config import ConfigError, PlannerConfig, SafetyConfig
from torchprobe.dynamics import rollout
from torchprobe.planner import Planner, initial_guesses
from torchprobe.planner.guesses import reference_controls
from torchprobe.synthetic import random_scene

BOUNDS = ((-5.0, 3.0), (-0.5, 0.5))


def _rolled(B=3, T=25, seed=0, heading=0.0):
    g = torch.Generator().manual_seed(seed)
    u = torch.stack([torch.empty(B, T).uniform_(-4.0, 2.5, generator=g),
                     torch.empty(B, T).uniform_(-0.4, 0.4, generator=g)], dim=-1).double()
    x0 = torch.tensor([[1.0, -2.0, heading, 12.0]] * B, dtype=torch.float64)
    return u, rollout(x0, u, 0.1)


def test_reference_controls_recover_the_rollouts_controls():
    u, ref = _rolled()
    assert torch.allclose(reference_controls(ref, 0.1, *BOUNDS), u, atol=1e-10)


def test_reference_controls_wrap_the_heading_across_pi():
    # headings cross +pi (and the reference stores them wrapped to [-pi, pi])
    u, ref = _rolled(heading=math.pi - 0.05, seed=1)
    wrapped = ref.clone()
    wrapped[..., 2] = torch.atan2(torch.sin(ref[..., 2]), torch.cos(ref[..., 2]))
    assert (wrapped[..., 2] - ref[..., 2]).abs().max() > 6.0  # the wrap happened
    assert torch.allclose(reference_controls(wrapped, 0.1, *BOUNDS), u, atol=1e-9)


def test_reference_controls_stay_inside_the_bounds():
    ref = torch.zeros(2, 6, 4, dtype=torch.float64)
    ref[0, :, 3] = torch.tensor([0.0, 10.0, 0.0, 10.0, 10.0, 10.0])  # ±100 m/s² steps
    ref[1, :, 2] = torch.tensor([0.0, 1.0, 0.0, -1.0, -1.0, -1.0])   # ±10 rad/s turns
    out = reference_controls(ref, 0.1, *BOUNDS)
    for j, (lo, hi) in enumerate(BOUNDS):
        assert (out[..., j] > lo).all() and (out[..., j] < hi).all()
    # 2 % of the half-width inside: acceleration centre -1, half 4; yaw rate centre 0, half 0.5
    assert out[0, 0, 0] == pytest.approx(-1.0 + 0.98 * 4.0) and out[0, 1, 0] == pytest.approx(-1.0 - 0.98 * 4.0)
    assert out[1, 0, 1] == pytest.approx(0.49) and out[1, 1, 1] == pytest.approx(-0.49)


def test_guesses_per_candidate():
    B, C, T = 2, 3, 25
    refs = torch.stack([_rolled(B, T, seed=10 + c)[1] for c in range(C)], dim=1)  # (B, C, T+1, 4)
    names = ("warm", "reference", "coast", "brake")
    u0 = initial_guesses(names, None, B, T, *BOUNDS, torch.float64, "cpu", reference=refs, dt=0.1)
    assert u0.shape == (B, C, len(names), T, 2)
    zeros = torch.zeros(T, 2, dtype=torch.float64)
    for b in range(B):
        for c in range(C):
            # not bit-equal: the batched call's vectorised atan2/tanh may round the last bit differently
            torch.testing.assert_close(u0[b, c, 1], reference_controls(refs[b, c], 0.1, *BOUNDS), rtol=0, atol=1e-12)
            assert torch.equal(u0[b, c, 0], zeros) and torch.equal(u0[b, c, 2], zeros)  # warm without a start: coast
            assert torch.all(u0[b, c, 3, :, 0] == -3.0)
    warm = torch.full((B, T, 2), 0.25, dtype=torch.float64)
    u1 = initial_guesses(names, warm, B, T, *BOUNDS, torch.float64, "cpu", reference=refs, dt=0.1)
    assert torch.equal(u1[:, :, 0], warm[:, None].expand(B, C, T, 2))
    # without references: (B, G, T, 2), and the reference guess refuses
    u2 = initial_guesses(("warm", "coast"), None, B, T, *BOUNDS, torch.float64, "cpu")
    assert u2.shape == (B, 2, T, 2) and not u2.any()
    with pytest.raises(ValueError, match="reference"):
        initial_guesses(("reference",), None, B, T, *BOUNDS, torch.float64, "cpu")


def test_unknown_guess_is_a_config_error():
    with pytest.raises(ConfigError, match="refrence.*did you mean 'reference'"):
        PlannerConfig(guesses=("refrence",)).check("planner")


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_the_planner_starts_each_candidate_from_its_own_reference(backend):
    # one iteration at a negligible step: each row's plan is its start, and the planner
    # returns its chosen candidate's reference controls
    s = random_scene(2, dtype=torch.float64, seed=3)
    refs = torch.stack([s.reference, s.reference.clone()], dim=1)
    refs[:, 1, :, 3] += 0.05 * torch.arange(refs.shape[2], dtype=torch.float64)  # the second one speeds up
    cfg = PlannerConfig(name="no_probing", iterations=1, lr=1e-9, guesses=("reference",), backend=backend,
                        safety=SafetyConfig(enabled=False))  # the start itself may fail the check: no escape
    pick = torch.tensor([[1e6, 0.0], [0.0, 1e6]], dtype=torch.float64)  # scene 0 takes candidate 1, scene 1 candidate 0
    r = Planner(cfg).plan(s.ego, refs, s.prediction, candidate_cost=pick)
    assert r.diagnostics.chosen.tolist() == [1, 0]
    for b, c in ((0, 1), (1, 0)):
        assert torch.allclose(r.controls[b], reference_controls(refs[b, c], 0.1, *BOUNDS), atol=1e-6)
    assert not torch.allclose(r.controls[0], reference_controls(refs[0, 0], 0.1, *BOUNDS), atol=1e-3)
