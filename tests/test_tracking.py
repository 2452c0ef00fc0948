"""Utility (tracking + effort) cost vs numpy (DESIGN.md item 2)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchprobe import utility_cost
from torchprobe.tracking import wrap_angle


def np_utility(states, reference, controls, q, r, frame="world"):
    err = states[:, 1:] - reference[:, 1:]
    err[..., 2] = np.mod(err[..., 2] + np.pi, 2 * np.pi) - np.pi
    if frame == "reference":  # position error in the reference's frame, by a rotation matrix per step
        th = reference[:, 1:, 2]
        rot = np.stack([np.stack([np.cos(th), np.sin(th)], -1), np.stack([-np.sin(th), np.cos(th)], -1)], -2)
        err[..., :2] = np.einsum("btij,btj->bti", rot, err[..., :2])
    return (err**2 * q).sum(axis=(1, 2)) + (controls**2 * r).sum(axis=(1, 2))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("B", [1, 5])
@pytest.mark.parametrize("frame", ["world", "reference"])
def test_utility_cost_vs_numpy(rng, dtype, B, frame):
    T = 7
    states = rng.normal(size=(B, T + 1, 4))
    reference = rng.normal(size=(B, T + 1, 4))
    controls = rng.normal(size=(B, T, 2))
    q = np.array([1.0, 2.0, 0.5, 0.3])
    r = np.array([0.1, 1.5])
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    got = utility_cost(t(states), t(reference), t(controls), t(q), t(r), frame)
    assert got.shape == (B,)
    tol = dict(rtol=1e-10) if dtype == torch.float64 else dict(rtol=1e-5)
    np.testing.assert_allclose(got.double().numpy(), np_utility(states, reference, controls, q, r, frame), **tol)


def test_step_zero_not_penalised():
    states = torch.zeros(1, 4, 4, dtype=torch.float64)
    ref = torch.zeros(1, 4, 4, dtype=torch.float64)
    states[0, 0] = torch.tensor([10.0, -3.0, 1.0, 5.0])  # only step 0 differs
    c = utility_cost(states, ref, torch.zeros(1, 3, 2, dtype=torch.float64), torch.ones(4, dtype=torch.float64),
                     torch.ones(2, dtype=torch.float64))
    assert c.item() == 0.0


def test_heading_error_is_wrapped():
    states = torch.zeros(1, 2, 4, dtype=torch.float64)
    ref = torch.zeros(1, 2, 4, dtype=torch.float64)
    states[0, 1, 2] = 3.1
    ref[0, 1, 2] = -3.1  # true angular difference 2π - 6.2 ≈ 0.0832
    q = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    c = utility_cost(states, ref, torch.zeros(1, 1, 2, dtype=torch.float64), q, torch.zeros(2, dtype=torch.float64))
    assert c.item() == pytest.approx((2 * np.pi - 6.2) ** 2, rel=1e-9)
    a = torch.tensor([0.0, np.pi / 2, 3 * np.pi, -3 * np.pi / 2, 7.0], dtype=torch.float64)
    w = wrap_angle(a)
    assert torch.all(w > -np.pi - 1e-12) and torch.all(w <= np.pi + 1e-12)
    torch.testing.assert_close(torch.cos(w), torch.cos(a))
    torch.testing.assert_close(torch.sin(w), torch.sin(a))


def test_position_error_is_in_the_reference_frame():
    # a reference heading along -y (the intersection's route): 1 m off to the side of
    # it is a cross-track error, whatever its world axis
    states = torch.zeros(1, 2, 4, dtype=torch.float64)
    ref = torch.zeros(1, 2, 4, dtype=torch.float64)
    ref[0, 1, 2] = -np.pi / 2
    states[0, 1, 2] = -np.pi / 2
    states[0, 1, 0] = 1.0  # world x: across a path that runs along -y
    zero_u = torch.zeros(1, 1, 2, dtype=torch.float64)
    r = torch.zeros(2, dtype=torch.float64)
    along_only = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    across_only = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    f = "reference"
    assert utility_cost(states, ref, zero_u, along_only, r, f).item() == pytest.approx(0.0, abs=1e-12)
    assert utility_cost(states, ref, zero_u, across_only, r, f).item() == pytest.approx(1.0, rel=1e-12)
    assert utility_cost(states, ref, zero_u, along_only, r).item() == pytest.approx(1.0, rel=1e-12)  # world x
    with pytest.raises(ValueError, match="frame"):
        utility_cost(states, ref, zero_u, along_only, r, "road")


def test_utility_gradcheck(rng):
    T = 3
    args = [torch.tensor(rng.normal(size=s), requires_grad=True) for s in [(2, T + 1, 4), (2, T + 1, 4), (2, T, 2)]]
    q = torch.tensor([1.0, 2.0, 0.5, 0.3], dtype=torch.float64, requires_grad=True)
    r = torch.tensor([0.1, 1.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(utility_cost, (*args, q, r), eps=1e-6, atol=1e-6)
