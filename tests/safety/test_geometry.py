"""Oriented-box geometry against an independent reference: densely sampled box
outlines (a point-in-box test in each box's own frame), away from the touching
configurations where sampling cannot decide."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.safety.geometry import box_corners, box_disc_distance, box_distance, boxes_overlap

L, W = 5.0, 2.0


def outline(x, y, th, n=200):
    """(4n, 2) points on the outline of a box."""
    c, s = math.cos(th), math.sin(th)
    u = np.linspace(-0.5, 0.5, n, endpoint=False)
    local = np.concatenate([np.stack([u * L, np.full(n, W / 2)], 1), np.stack([np.full(n, -L / 2), u * W], 1),
                            np.stack([-u * L, np.full(n, -W / 2)], 1), np.stack([np.full(n, L / 2), -u * W], 1)])
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1)


def inside(points, x, y, th):
    c, s = math.cos(th), math.sin(th)
    d = points - [x, y]
    lon, lat = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lon) <= L / 2) & (np.abs(lat) <= W / 2)


def ref_distance(a, b):
    pa, pb = outline(*a), outline(*b)
    if inside(pa, *b).any() or inside(pb, *a).any():
        return 0.0
    return float(np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min())


def test_corners_of_a_rotated_box():
    c = box_corners(torch.tensor([1.0, 2.0]), torch.tensor(math.pi / 2), L, W)
    want = {(0.0, 4.5), (2.0, 4.5), (2.0, -0.5), (0.0, -0.5)}
    assert {tuple(np.round(p, 6) + 0.0) for p in c.numpy()} == want


def test_overlap_and_distance_match_sampled_outlines():
    rng = np.random.default_rng(0)
    cases = []
    while len(cases) < 300:
        a = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        b = (rng.uniform(-8, 8), rng.uniform(-6, 6), rng.uniform(-math.pi, math.pi))
        d = ref_distance(a, b)
        if d == 0.0 or d > 0.08:  # sampling decides these; the touching band it cannot
            cases.append((a, b, d))
    A = torch.tensor([c[0] for c in cases], dtype=torch.float64)
    Bx = torch.tensor([c[1] for c in cases], dtype=torch.float64)
    hit = boxes_overlap(A[:, :2], A[:, 2], Bx[:, :2], Bx[:, 2], L, W)
    dist = box_distance(A[:, :2], A[:, 2], Bx[:, :2], Bx[:, 2], L, W)
    ref = np.array([c[2] for c in cases])
    assert (hit.numpy() == (ref == 0.0)).all()
    assert np.allclose(dist.numpy(), ref, atol=0.03)  # sampling step 2.5 cm on the long edges
    assert (ref == 0).sum() > 30 and (ref > 0).sum() > 100


@pytest.mark.parametrize("gap", [0.5, 0.0])
def test_nose_to_tail_and_side_by_side(gap):
    z = torch.tensor(0.0, dtype=torch.float64)
    a = torch.tensor([0.0, 0.0], dtype=torch.float64)
    ahead = torch.tensor([L + gap + 1e-9, 0.0], dtype=torch.float64)
    assert math.isclose(float(box_distance(a, z, ahead, z)), gap, abs_tol=1e-6)
    beside = torch.tensor([0.0, W + gap + 1e-9], dtype=torch.float64)
    assert math.isclose(float(box_distance(a, z, beside, z)), gap, abs_tol=1e-6)
    # a margin grows both boxes: 0.3 m each side closes a 0.5 m gap
    assert bool(boxes_overlap(a, z, ahead, z, margin=0.3)) == (gap < 0.6)


def test_box_disc_distance_matches_sampling():
    rng = np.random.default_rng(1)
    for _ in range(100):
        th = rng.uniform(-math.pi, math.pi)
        centre = rng.uniform(-7, 7, size=2)
        r = rng.uniform(0.2, 3.0)
        pts = outline(0.0, 0.0, th, n=400)
        d_out = np.sqrt(((pts - centre) ** 2).sum(-1)).min()
        ins = inside(centre[None], 0.0, 0.0, th)[0]
        ref = (-d_out if ins else d_out) - r
        got = float(box_disc_distance(torch.zeros(2, dtype=torch.float64), torch.tensor(th, dtype=torch.float64),
                                      torch.tensor(centre), r))
        assert abs(got - ref) < 0.02 or (ins and got <= -r + 1e-9)
