"""Route references: arc length and speed profile against a hand computation."""
import math

import torch

from torchprobe.runner.route import route_reference


def _arc(radius=20.0, P=200):
    """A quarter circle of known radius (counter-clockwise from (0, -R) about the origin)."""
    a = torch.linspace(-math.pi / 2, 0.0, P, dtype=torch.float64)
    return torch.stack([radius * torch.cos(a), radius * torch.sin(a)], -1)


def test_straight_route_positions_and_speeds():
    route = torch.stack([torch.linspace(0, 100, 101, dtype=torch.float64), torch.zeros(101, dtype=torch.float64)],
                        -1)[None]
    ego = torch.tensor([[10.0, 0.0, 0.0, 4.0]], dtype=torch.float64)
    ref = route_reference(ego, route, 25, 0.1, 8.0, fractions=(1.0, 0.0), accel=2.0)
    assert ref.shape == (1, 2, 26, 4)
    t = torch.arange(26, dtype=torch.float64) * 0.1
    # candidate 0 accelerates at 2 m/s² from 4 to 8 m/s (reached at 2 s), candidate 1 brakes to 0 (at 2 s)
    v_go = torch.clamp(4.0 + 2.0 * t, max=8.0)
    v_stop = torch.clamp(4.0 - 2.0 * t, min=0.0)
    assert torch.allclose(ref[0, 0, :, 3], v_go, atol=1e-9) and torch.allclose(ref[0, 1, :, 3], v_stop, atol=1e-9)
    x_go = 10.0 + torch.where(t <= 2.0, 4.0 * t + t * t, 12.0 + 8.0 * (t - 2.0))
    assert torch.allclose(ref[0, 0, :, 0], x_go, atol=1e-9)
    assert torch.allclose(ref[0, 1, -1, 0], torch.tensor(14.0, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(ref[..., 1], torch.zeros_like(ref[..., 1])) and torch.allclose(ref[..., 2], torch.zeros_like(ref[..., 2]), atol=1e-9)


def test_arc_route_stays_on_circle_and_offset_decays():
    R = 20.0
    route = _arc(R)[None]
    ego = torch.tensor([[0.0, -R - 1.0, 0.0, 5.0]], dtype=torch.float64)  # 1 m right of the route start
    ref = route_reference(ego, route, 25, 0.1, 5.0, fractions=(1.0,), lateral_time=1.0)
    r = ref[0, 0, :, :2].norm(dim=-1)
    assert abs(float(r[0]) - (R + 1.0)) < 1e-6
    assert torch.allclose(r[11:], torch.full_like(r[11:], R), atol=2e-3)  # on the circle after 1 s
    # arc length 5 m/s × 2.5 s = 12.5 m -> angle 12.5 / R from the start
    end = ref[0, 0, -1, :2]
    ang = math.atan2(float(end[1]), float(end[0]))
    assert abs(ang - (-math.pi / 2 + 12.5 / R)) < 2e-3
    assert abs(float(ref[0, 0, -1, 2]) - (12.5 / R)) < 5e-3  # heading = tangent


def _straight(length=200.0):
    n = int(length) + 1
    return torch.stack([torch.linspace(0, length, n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)], -1)


def test_stop_candidate_stops_at_the_line_when_it_can():
    # 6 m/s, 6 m to the stop point: stopping there needs 3 m/s² (> accel 2, < brake 5)
    ego = torch.tensor([[0.0, 0.0, 0.0, 6.0]], dtype=torch.float64)
    ref = route_reference(ego, _straight()[None], 50, 0.1, 6.0, accel=2.0, stop=torch.tensor([6.0]), brake=5.0,
                          box_fraction=0.5)
    go, slow, stop = ref[0, :, -1]
    assert float(stop[3]) == 0.0 and 5.7 <= float(stop[0]) <= 6.3  # stands at the line (to within a few dm)
    assert float(go[3]) == 6.0 and float(slow[3]) == 3.0  # go and slow enter the box as before
    # the default box_fraction (0.75) holds "slow" (half the route speed) to the line as well: go or wait
    ref = route_reference(ego, _straight()[None], 50, 0.1, 6.0, accel=2.0, stop=torch.tensor([6.0]), brake=5.0)
    go, slow, stop = ref[0, :, -1]
    assert float(go[3]) == 6.0 and float(slow[3]) == 0.0 and float(stop[3]) == 0.0
    assert 5.7 <= float(slow[0]) <= 6.3
    # never slower than braking at the 3 m/s² the line needs
    v = ref[0, 2, :, 3]
    assert float((v[:-1] - v[1:]).max()) <= 3.0 * 0.1 + 1e-9


def test_far_from_the_line_the_stop_candidate_is_unchanged():
    ego = torch.tensor([[0.0, 0.0, 0.0, 6.0]], dtype=torch.float64)
    with_line = route_reference(ego, _straight()[None], 25, 0.1, 6.0, stop=torch.tensor([40.0]))
    without = route_reference(ego, _straight()[None], 25, 0.1, 6.0)
    nan_line = route_reference(ego, _straight()[None], 25, 0.1, 6.0, stop=torch.tensor([math.nan]))
    assert torch.equal(with_line, without) and torch.equal(nan_line, without)


def test_past_the_point_of_no_return_no_candidate_stands():
    # 3 m left at 6 m/s needs 6 m/s² > brake 5: committed; and inside the box (stop point behind)
    ego = torch.tensor([[0.0, 0.0, 0.0, 6.0], [10.0, 0.0, 0.0, 1.0], [10.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    ref = route_reference(ego, _straight()[None].expand(3, -1, -1), 50, 0.1, 6.0, fractions=(1.0, 0.5, 0.0),
                          stop=torch.tensor([3.0, 5.0, 5.0]), brake=5.0, box_fraction=0.5)
    # every candidate's speed tends to at least half the route speed (3 m/s)
    assert torch.allclose(ref[0, :, -1, 3], torch.tensor([6.0, 3.0, 3.0], dtype=torch.float64))
    assert torch.allclose(ref[1, :, -1, 3], torch.tensor([6.0, 3.0, 3.0], dtype=torch.float64))
    assert bool((ref[1, 2, 1:, 3] > 1.0).all())  # the slow ego speeds up, not down
    assert torch.allclose(ref[2, :, -1, 3], torch.tensor([6.0, 3.0, 3.0], dtype=torch.float64))  # and one standing
