"""Modes that run into the agent ahead, vs a scalar loop over the closed-form gaps."""
import math

import pytest
import torch

from torchprobe.runner.leaders import leader_feasible_modes
from torchprobe.types import GaussianMixture

D64 = torch.float64
L, W, GAP, DT, T = 5.0, 2.0, 2.0, 0.1, 25
ACC = (-1.5, -0.5, 0.0, 0.5, 1.5)


def _along(s0, v0, a, t):
    return s0 + v0 * t + 0.5 * a * t * t


def _mixture(agents, angle=0.0, probs=None, mask=None, drift=None):
    """agents: list of (s0, lateral, v0); every agent gets the five constant-acceleration
    modes ACC (mean path rotated by ``angle``); probs default: all on 'hold'. ``drift``:
    per agent a sideways speed [m/s] (it leaves its lane)."""
    t = torch.arange(1, T + 1, dtype=D64) * DT
    c, s = math.cos(angle), math.sin(angle)
    rows = []
    for n, (s0, lat, v0) in enumerate(agents):
        modes = []
        for a in ACC:
            x = _along(s0, v0, a, t)
            y = lat + (0.0 if drift is None else drift[n]) * t
            modes.append(torch.stack([c * x - s * y, s * x + c * y], -1))
        rows.append(torch.stack(modes))
    means = torch.stack(rows)[None]  # (1, N, K, T, 2)
    N, K = len(agents), len(ACC)
    covs = (0.1 * torch.eye(2, dtype=D64)).expand(1, N, K, T, 2, 2).clone()
    if probs is None:
        probs = torch.zeros(1, N, K, dtype=D64)
        probs[..., 2] = 1.0
    mask = torch.ones(1, N, dtype=torch.bool) if mask is None else mask
    return GaussianMixture(means, covs, probs, mask)


def _expected(agents, i):
    """Scalar loop: mode k of agent i is feasible iff its bumper gap to every leader's
    hold path stays >= min(GAP, gap at t = 1) (if none is, all are)."""
    s0, lat, v0 = agents[i]
    leaders = [(sj, vj) for j, (sj, lj, vj) in enumerate(agents)
               if j != i and abs(lj - lat) < W and _along(sj, vj, 0.0, DT) > _along(s0, v0, 0.0, DT)]
    out = []
    for a in ACC:
        ok = True
        for sj, vj in leaders:
            now = _along(sj, vj, 0.0, DT) - _along(s0, v0, 0.0, DT) - L
            need = min(GAP, now)
            gaps = [_along(sj, vj, 0.0, n * DT) - _along(s0, v0, a, n * DT) - L for n in range(1, T + 1)]
            ok &= min(gaps) >= need - 1e-6
        out.append(ok)
    return out if any(out) else [True] * len(ACC)


@pytest.mark.parametrize("angle", [0.0, 0.6, -2.0])
def test_closing_on_a_slower_leader_rules_out_the_fast_modes(angle):
    agents = [(0.0, 0.0, 6.0), (10.0, 0.0, 4.5)]  # 5 m bumper gap, closing at 1.5 m/s
    got = leader_feasible_modes(_mixture(agents, angle), L, W, GAP)[0]
    assert got[0].tolist() == _expected(agents, 0)
    assert got[0].tolist() == [True, True, False, False, False]  # only the yielding modes keep 2 m
    wide = [(0.0, 0.0, 6.0), (12.0, 0.0, 4.5)]  # 7 m: holding keeps 3.25 m over 2.5 s
    assert leader_feasible_modes(_mixture(wide, angle), L, W, GAP)[0, 0].tolist() == _expected(wide, 0) \
        == [True, True, True, False, False]
    assert got[1].all()  # the leader has nobody ahead


def test_no_constraint_from_the_next_lane_from_behind_or_from_padding():
    agents = [(0.0, 0.0, 6.0), (8.0, 4.0, 3.0)]  # slow car in the next lane: no leader
    assert leader_feasible_modes(_mixture(agents), L, W, GAP).all()
    agents = [(10.0, 0.0, 3.0), (0.0, 0.0, 9.0)]  # agent 0's only neighbour is behind it
    got = leader_feasible_modes(_mixture(agents), L, W, GAP)[0]
    assert got[0].all() and got[1].tolist() == _expected(agents, 1)
    pad = torch.tensor([[True, False]])
    assert leader_feasible_modes(_mixture([(0.0, 0.0, 6.0), (8.0, 0.0, 1.0)], mask=pad), L, W, GAP).all()


def test_already_too_close_only_forbids_closing_further_and_all_infeasible_keeps_all():
    agents = [(0.0, 0.0, 6.0), (6.5, 0.0, 6.0)]  # 1.5 m bumper gap, same speed
    got = leader_feasible_modes(_mixture(agents), L, W, GAP)[0, 0]
    assert got.tolist() == _expected(agents, 0) == [True, True, True, False, False]
    agents = [(0.0, 0.0, 12.0), (6.0, 0.0, 0.0)]  # will hit a stopped car whatever it does
    assert leader_feasible_modes(_mixture(agents), L, W, GAP)[0, 0].all()


def test_leader_path_is_its_probability_weighted_mean():
    # the leader is predicted to brake hard (all mass on -1.5): the follower's hold mode
    # then runs into it, and only that distinguishes it from a leader that holds
    agents = [(0.0, 0.0, 6.0), (10.0, 0.0, 6.0)]  # 5 m bumper gap, same speed
    hold = leader_feasible_modes(_mixture(agents), L, W, GAP)[0, 0]
    probs = torch.zeros(1, 2, 5, dtype=D64)
    probs[0, 0, 2], probs[0, 1, 0] = 1.0, 1.0
    brake = leader_feasible_modes(_mixture(agents, probs=probs), L, W, GAP)[0, 0]
    assert hold.tolist() == [True, True, True, True, False]  # +1.5 closes 4.7 m in 2.5 s
    assert brake.tolist() == [True, False, False, False, False]  # 5 - ½ (1.5 - 0.5) 2.5² < 2


def test_a_leader_that_leaves_the_lane_stops_constraining():
    # as in the first test (5 m bumper gap, closing at 1.5 m/s), but the leader moves
    # sideways at 2 m/s: it is clear of the follower (2 m) after 1 s, before any mode
    # closes the gap below 2 m, so every mode counts
    agents = [(0.0, 0.0, 6.0), (10.0, 0.0, 4.5)]
    assert leader_feasible_modes(_mixture(agents, drift=[0.0, 2.0]), L, W, GAP)[0, 0].all()
    # drifting slowly (0.5 m/s: still overlapping at 2.5 s) it still rules the fast modes out
    slow = leader_feasible_modes(_mixture(agents, drift=[0.0, 0.5]), L, W, GAP)[0, 0]
    assert slow.tolist() == [True, True, False, False, False]
