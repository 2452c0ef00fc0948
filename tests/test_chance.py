"""CC-MPC chance constraints (torchprobe/chance.py) against independent references:
the quantile against sampled probabilities, the circle pairs against a plain
loop, and the circle cover against exact rectangle overlap (separating axes)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.chance import agent_circles, chance_margins, circle_offsets, covariance_entries, path_headings
from torchprobe.config import ChanceConfig, ConfigError

L, W = 5.0, 2.0


def one_agent(mean_path, cov=None, T=None):
    """means (1, 1, 1, T, 2), covs, probs, mask for a single agent mode."""
    m = torch.as_tensor(np.asarray(mean_path, dtype=float))[None, None, None]
    T = m.shape[-2]
    c = torch.zeros(1, 1, 1, T, 2, 2, dtype=torch.float64) if cov is None else \
        torch.as_tensor(cov, dtype=torch.float64).expand(1, 1, 1, T, 2, 2).clone()
    return m, c, torch.ones(1, 1, 1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.bool)


def test_one_point_quantile_matches_sampled_probability():
    # at g = 0 the agent crosses the half-plane at distance r_safe with probability ε
    rng = np.random.default_rng(0)
    eps, r_safe = 0.05, 3.0
    C = np.array([[0.8, 0.3], [0.3, 0.5]])
    ego = np.array([0.0, 0.0])
    a = np.array([0.6, -0.8])  # unit vector from the agent's mean to the ego
    spread = math.sqrt(a @ C @ a)
    z = 1.6448536269514722  # Φ⁻¹(0.95)
    mu = ego - a * (r_safe + z * spread)
    means, covs, probs, mask = one_agent([mu], C)
    g = chance_margins(torch.tensor(np.array([[ego]])), means, covs, probs, mask, eps, r_safe)
    assert abs(float(g)) < 1e-9
    x = rng.multivariate_normal(mu, C, size=400_000)
    p = np.mean((ego - x) @ a < r_safe)
    assert abs(p - eps) < 0.002


def test_circle_pairs_match_a_loop():
    rng = np.random.default_rng(1)
    T = 4
    ego_pos = rng.uniform(-3, 3, (T, 2))
    ego_h = rng.uniform(-0.5, 0.5, T)
    start, h = rng.uniform(-2, 2, 2), 0.3
    path = start + np.outer(np.arange(1, T + 1) * 0.8, [math.cos(h), math.sin(h)])
    C = np.array([[0.3, 0.1], [0.1, 0.2]])
    means, covs, probs, mask = one_agent(path, C)
    g = chance_margins(torch.tensor(ego_pos[None]), means, covs, probs, mask, 0.05, 3.25,
                       ego_heading=torch.tensor(ego_h[None]), circles=2, length=L)
    # the solver's path: the plan-independent agent circles and covariance entries computed once
    g_pre = chance_margins(torch.tensor(ego_pos[None]), means, covs, probs, mask, 0.05, 3.25,
                           ego_heading=torch.tensor(ego_h[None]), circles=2, length=L,
                           agents=agent_circles(means, 2, L, W, 3.25), cov=covariance_entries(covs))
    z = 1.6448536269514722
    for t in range(T):
        best = math.inf
        for oe in (-L / 4, L / 4):
            pe = ego_pos[t] + oe * np.array([math.cos(ego_h[t]), math.sin(ego_h[t])])
            for oa in (-L / 4, L / 4):
                pa = path[t] + oa * np.array([math.cos(h), math.sin(h)])
                a = (pe - pa) / np.linalg.norm(pe - pa)
                best = min(best, a @ (pe - pa) - 3.25 - z * math.sqrt(a @ C @ a))
        assert float(g[0, 0, 0, t]) == pytest.approx(best, abs=1e-9)
        assert float(g_pre[0, 0, 0, t]) == pytest.approx(best, abs=1e-9)


def rectangle(centre, heading):
    c, s = math.cos(heading), math.sin(heading)
    u, v = np.array([c, s]), np.array([-s, c])
    return np.array([centre + sx * L / 2 * u + sy * W / 2 * v for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def overlap(r1, r2):
    """Separating axis test for two convex polygons."""
    for poly in (r1, r2):
        for i in range(len(poly)):
            e = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-e[1], e[0]])
            p1, p2 = r1 @ n, r2 @ n
            if p1.max() < p2.min() or p2.max() < p1.min():
                return False
    return True


@pytest.mark.parametrize("standing", [False, True])
def test_two_circles_flag_every_body_overlap(standing):
    # with no uncertainty, overlapping 5 x 2 m bodies must always violate the constraint,
    # also for an agent standing still (no heading in its predicted path)
    rng = np.random.default_rng(2)
    cfg = ChanceConfig()
    hits = 0
    for _ in range(3000):
        pe, pa = rng.uniform(-4, 4, 2), rng.uniform(-4, 4, 2)
        he, ha = rng.uniform(-math.pi, math.pi, 2)
        if not overlap(rectangle(pe, he), rectangle(pa, ha)):
            continue
        hits += 1
        back = 0.0 if standing else 0.5
        path = np.stack([pa - back * np.array([math.cos(ha), math.sin(ha)]), pa])  # heading ha
        means, covs, probs, mask = one_agent(path)
        g = chance_margins(torch.tensor(np.array([[pe, pe]])), means, covs, probs, mask, cfg.epsilon, cfg.r_safe,
                           ego_heading=torch.tensor(np.array([[he, he]])), circles=cfg.circles, length=cfg.length,
                           width=cfg.width)
        assert float(g[0, 0, 0, 1]) < 0.0, (pe, he, pa, ha)
    assert hits > 300


def test_nose_into_a_passing_car_seen_only_with_circles():
    # Monte Carlo lane change seed 3, CC-MPC at 2.0 s: ego (60.0, 1.2) heading 0.27 rad,
    # the agent at (63.5, 4.0) heading 0, centres 4.5 m apart; a moment later, turned
    # a little further in, the ego's front corner is inside the agent's flank
    ego, he = np.array([60.2, 1.4]), 0.30
    agent = np.array([64.1, 4.0])
    assert overlap(rectangle(ego, he), rectangle(agent, 0.0))
    means, covs, probs, mask = one_agent([agent - [0.6, 0.0], agent])
    point = chance_margins(torch.tensor(np.array([[ego, ego]])), means, covs, probs, mask, 0.05, 3.0)
    assert float(point[0, 0, 0, 1]) > 0.5  # one point per car: "safe"
    circ = chance_margins(torch.tensor(np.array([[ego, ego]])), means, covs, probs, mask, 0.05, 3.25,
                          ego_heading=torch.tensor(np.array([[he, he]])), circles=2)
    assert float(circ[0, 0, 0, 1]) < 0.0


def test_beside_in_the_next_lane_is_feasible():
    # side by side, lane centres 4 m apart, same heading: 0.75 m of margin for the uncertainty
    means, covs, probs, mask = one_agent([[-0.6, 4.0], [0.0, 4.0]])
    g = chance_margins(torch.tensor([[[0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64), means, covs, probs, mask,
                       0.05, 3.25, ego_heading=torch.zeros(1, 2, dtype=torch.float64), circles=2)
    assert float(g[0, 0, 0, 1]) == pytest.approx(0.75)


def test_headings_of_standing_and_moving_modes():
    t = torch.arange(5, dtype=torch.float64)
    moving = torch.stack([t, 0.5 * t], -1)
    standing = torch.zeros(5, 2, dtype=torch.float64)
    # a mode that turns to +y and stops there keeps +y; one that starts off late takes its first move
    stops = torch.tensor([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0]], dtype=torch.float64)
    starts = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [-2.0, 0.0]], dtype=torch.float64)
    # (B=2, N=2, K=2, T, 2): agent (0, 0) moving + standing mode; (0, 1) stops / starts; (1, 0) all standing
    means = torch.stack([torch.stack([torch.stack([moving, standing]), torch.stack([stops, starts])]),
                         torch.stack([torch.stack([standing, standing]), torch.stack([moving, moving])])])
    tan, known = path_headings(means)
    d = torch.tensor([2.0, 1.0], dtype=torch.float64) / math.sqrt(5.0)
    assert torch.allclose(tan[0, 0, 0], d.expand(5, 2))
    assert torch.allclose(tan[0, 0, 1], d.expand(5, 2))  # standing mode: the agent's moving mode
    assert torch.allclose(tan[0, 1, 0], torch.tensor([0.0, 1.0], dtype=torch.float64).expand(5, 2))
    assert torch.allclose(tan[0, 1, 1], torch.tensor([-1.0, 0.0], dtype=torch.float64).expand(5, 2))
    assert known[0].all() and known[1, 1].all() and not known[1, 0].any()
    assert torch.equal(tan[1, 0], torch.zeros(2, 5, 2, dtype=torch.float64))
    assert torch.allclose(circle_offsets(2, 5.0), torch.tensor([-1.25, 1.25]))
    assert torch.equal(circle_offsets(1, 5.0), torch.zeros(1))


def test_circles_need_the_heading_and_a_valid_count():
    means, covs, probs, mask = one_agent([[0.0, 4.0], [1.0, 4.0]])
    with pytest.raises(ValueError, match="ego_heading"):
        chance_margins(torch.zeros(1, 2, 2, dtype=torch.float64), means, covs, probs, mask, 0.05, 3.0, circles=2)
    for bad in (0, 1.5, True):
        with pytest.raises(ConfigError, match="circles"):
            ChanceConfig(circles=bad).check("planner.chance")


def test_gradient_is_the_binding_pair_direction():
    # re-linearised: g is linear in the ego position along the binding pair's unit vector
    means, covs, probs, mask = one_agent([[2.0, 3.0], [3.0, 3.0]], [[0.2, 0.0], [0.0, 0.1]])
    pos = torch.tensor([[[0.0, 0.5], [0.5, 0.6]]], dtype=torch.float64, requires_grad=True)
    head = torch.tensor([[0.1, 0.2]], dtype=torch.float64)
    g = chance_margins(pos, means, covs, probs, mask, 0.05, 3.25, ego_heading=head, circles=2)
    g[0, 0, 0, 1].backward()
    pe = pos.detach()[0, 1].numpy()
    ego_c = [pe + o * np.array([math.cos(0.2), math.sin(0.2)]) for o in (-1.25, 1.25)]
    agent_c = [np.array([3.0 + o, 3.0]) for o in (-1.25, 1.25)]
    C = np.diag([0.2, 0.1])
    z = 1.6448536269514722

    def margin(e, a):
        u = (e - a) / np.linalg.norm(e - a)
        return u @ (e - a) - 3.25 - z * math.sqrt(u @ C @ u)
    e, a = min(((e, a) for e in ego_c for a in agent_c), key=lambda p: margin(*p))
    d = e - a
    grad = pos.grad[0, 1].numpy()
    assert np.allclose(grad, d / np.linalg.norm(d), atol=1e-9)
    assert torch.all(pos.grad[0, 0] == 0)
