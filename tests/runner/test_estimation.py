"""The estimator's metrics (torchprobe/runner/estimation.py): P(defensive) against a
particle-by-particle loop, the per-episode metrics against a hand-computed case
with a switching driver, the pooled curves, and the env's true types following
B.2's switch."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.envs import make_env
from torchprobe.runner.estimation import (classification_over_time, defensive_probability, estimator_metrics,
                                          merge_step_pairs)
from torchprobe.types import ParticleBelief


def test_defensive_probability_is_the_weight_above_the_threshold():
    g = torch.Generator().manual_seed(0)
    B, N, M = 3, 2, 7
    parts = torch.rand(B, N, M, 3, generator=g, dtype=torch.float64)
    logw = torch.randn(B, N, M, generator=g, dtype=torch.float64)
    logw = logw - torch.logsumexp(logw, -1, keepdim=True)
    thr = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)
    got = defensive_probability(ParticleBelief(parts, logw), thr)
    for b in range(B):
        for i in range(N):
            want = sum(math.exp(float(logw[b, i, m])) for m in range(M) if float(parts[b, i, m, 1]) > float(thr[b]))
            assert float(got[b, i]) == pytest.approx(want, abs=1e-12)
    # a NaN threshold (a scene without types) gives 0, never NaN
    assert torch.equal(defensive_probability(ParticleBelief(parts, logw), float("nan")), torch.zeros(B, N,
                                                                                                     dtype=torch.float64))


# two drivers, 5 observations (dt 0.5 s); driver 0 defensive, then aggressive from step 3
P = np.array([[0.50, 0.40], [0.70, 0.30], [0.80, 0.60], [0.60, 0.20], [0.30, 0.10]])
Y = np.array([[True, False], [True, False], [True, False], [False, False], [False, False]])


def test_metrics_by_hand():
    m = estimator_metrics(P, Y, merge_step=2, dt=0.5)
    # at step 2: driver 0 P 0.8 defensive (right), driver 1 P 0.6 defensive (wrong)
    assert m["classified"] == pytest.approx(50.0)
    assert m["brier"] == pytest.approx(((0.8 - 1) ** 2 + 0.6 ** 2) / 2)
    assert m["log_loss"] == pytest.approx((-math.log(0.8) - math.log(0.4)) / 2)
    # driver 0 right since step 1 (0.5 at step 0 counts as wrong): 0.5 s
    assert m["time_to_classify"] == pytest.approx(0.5)
    # the switch at step 3: driver 0 still 0.6 (wrong), then 0.3 at step 4: one step, 0.5 s
    assert m["switch_delay"] == pytest.approx(0.5)
    # no merge: the last step; driver 0 right since step 4, driver 1 right at steps 3-4
    m = estimator_metrics(P, Y, merge_step=-1, dt=0.5)
    assert m["classified"] == 100.0 and m["time_to_classify"] == pytest.approx((2.0 + 1.5) / 2)


def test_undefined_cases():
    assert math.isnan(estimator_metrics(P[:, 1:], Y[:, 1:], 2, 0.5)["switch_delay"])  # nobody switches
    # never classified after the switch: the time to the end, a lower bound
    never = estimator_metrics(np.array([[0.9], [0.9], [0.9]]), np.array([[True], [False], [False]]), -1, 0.1)
    assert never["switch_delay"] == pytest.approx(0.2)
    assert all(math.isnan(v) for v in estimator_metrics(np.zeros((0, 2)), np.zeros((0, 2), bool), -1, 0.1).values())
    assert all(math.isnan(v) for v in estimator_metrics(np.zeros((4, 0)), np.zeros((4, 0), bool), -1, 0.1).values())


def test_pooled_over_episodes():
    rows = [dict(p_defensive=P.tolist(), defensive=Y.tolist(), merge_step=2),
            dict(p_defensive=P[:3, :1].tolist(), defensive=Y[:3, :1].tolist(), merge_step=-1),
            dict(p_defensive=[], defensive=[], merge_step=5)]  # no types: skipped
    p, y = merge_step_pairs(rows)
    assert p.tolist() == [0.8, 0.6, 0.8] and y.tolist() == [True, False, True]
    t, share, n = classification_over_time(rows, 0.5)
    assert t.tolist() == [0.0, 0.5, 1.0, 1.5, 2.0] and n.tolist() == [3, 3, 3, 2, 2]
    assert share.tolist() == pytest.approx([1 / 3, 1.0, 2 / 3, 1 / 2, 1.0])


def test_b2_true_type_switches_in_info():
    env = make_env("B.2")
    _, info = env.reset(seed=0)
    u = env.unwrapped
    switch = u.scene.switch
    assert info["agent_defensive"].tolist() == [True, False] and u.type_threshold() == pytest.approx(0.425)
    seen = []
    for _ in range(switch.step + 1):
        _, _, _, _, info = env.step(u.action_from_controls(0.0, 0.0))
        seen.append(bool(info["agent_defensive"][0]))
    assert seen[switch.step - 2] and not seen[switch.step - 1]  # after step `switch.step`: aggressive
    assert make_env("intersection").unwrapped.type_threshold() is None
