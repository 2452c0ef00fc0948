"""Candidate selection costs: progress given up and switching, by hand."""
import torch

from torchprobe.runner.reference import (UNUSED_CANDIDATE_COST, ReferenceConfig, candidate_costs, gap_references,
                                         unused_candidate_costs)


def test_candidate_costs_by_hand():
    T = 10
    t = torch.arange(T + 1, dtype=torch.float64) * 0.1
    # three candidates along x from 0: at 6, 3 and 8 m/s (the plain one covers 6 m/s x 1 s = 6 m)
    xs = [v * t for v in (6.0, 3.0, 8.0)]
    ref = torch.stack([torch.stack([x, torch.zeros_like(x), torch.zeros_like(x), torch.zeros_like(x)], -1)
                       for x in xs])[None]
    cfg = ReferenceConfig(progress_weight=2.0, switch_cost=5.0)
    cost = candidate_costs(ref, torch.tensor([6.0], dtype=torch.float64), torch.tensor([2]), cfg)
    # lost progress: 0, 3 m, 0 (ahead is not rewarded); switching away from 2 costs 5
    assert torch.allclose(cost, torch.tensor([[5.0, 2.0 * 3.0 + 5.0, 0.0]], dtype=torch.float64))
    first = candidate_costs(ref, torch.tensor([6.0], dtype=torch.float64), None, cfg)
    assert torch.allclose(first, torch.tensor([[0.0, 6.0, 0.0]], dtype=torch.float64))
    # switching priced only where ``switching`` holds (the runner: past commit_time)
    two = torch.cat([ref, ref])
    masked = candidate_costs(two, torch.tensor([6.0, 6.0], dtype=torch.float64), torch.tensor([2, 2]), cfg,
                             switching=torch.tensor([True, False]))
    assert torch.allclose(masked[0], cost[0]) and torch.allclose(masked[1], first[0])


def test_no_switch_price_after_a_probing_choice():
    # the runner hands previous = -1 for rows whose last choice was made while probing
    # (the candidates coincide then, so that choice commits to nothing)
    T = 5
    t = torch.arange(T + 1, dtype=torch.float64) * 0.1
    ref = torch.stack([torch.stack([6.0 * t] + [torch.zeros_like(t)] * 3, -1)] * 3)[None]
    cfg = ReferenceConfig(progress_weight=0.0, switch_cost=15.0)
    dist = torch.tensor([3.6], dtype=torch.float64)
    assert torch.equal(candidate_costs(ref, dist, torch.tensor([-1]), cfg), torch.zeros(1, 3, dtype=torch.float64))
    assert torch.equal(candidate_costs(ref, dist, torch.tensor([1]), cfg),
                       torch.tensor([[15.0, 0.0, 15.0]], dtype=torch.float64))


def test_copies_of_candidate_0_are_priced_out():
    # row 0: two vehicles in the target lane (y = 4) of three slots; row 1: none
    agents = torch.tensor([[[50.0, 4.0, 0.0, 6.0], [64.0, 4.0, 0.0, 6.0], [0.0, 0.0, 0.0, 0.0]]] * 2,
                          dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [False, False, False]])
    ego = torch.tensor([[57.0, 0.0, 0.0, 6.0]] * 2, dtype=torch.float64)

    def priced(cfg):
        valid = gap_references(ego, agents, mask, 25, 0.1, 4.0, cfg, 6.0, origin_y=0.0)[1]
        return unused_candidate_costs(valid).tolist()

    u = UNUSED_CANDIDATE_COST
    # behind the last and between the two are real; ahead of the leader is off by default
    assert priced(ReferenceConfig()) == [[0.0, 0.0, u, u], [0.0, u, u, u]]
    assert priced(ReferenceConfig(ahead_of_leader=True))[0] == [0.0, 0.0, 0.0, u]
