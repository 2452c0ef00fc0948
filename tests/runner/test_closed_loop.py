"""Closed loop in highway-env: it runs for every planner with finite metrics, a
batch equals its episodes run alone, fallbacks are counted and never send NaN,
episodes that end early leave the batch, and a run repeats exactly.

Short runs (T = 25 but few steps, few iterations) to keep this file fast; the
full scenes are run by hand (see the runner's report).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from torchprobe.config import BeliefConfig, ConfigError, ObjectiveConfig, PlannerConfig
from torchprobe.planner import Planner, braking_plan
from torchprobe.runner import (ClosedLoop, LoopConfig, ReferenceConfig, gap_references, gap_slots, lane_reference,
                               run_episodes)
from torchprobe.runner.belief_update import update_belief
from torchprobe.types import AgentReference, GaussianMixture, ParticleBelief

STEPS = 15
BELIEF = BeliefConfig(num_particles=32)
# the loop these mechanics were written against: plain GLK, no history prefill, no settle time
LOOP = LoopConfig(predictor="glk", belief=BELIEF, prefill_history=False, settle_time=None)
SCENES, SEEDS = ["A.1", "B.1"], [0, 1]  # mixed agent counts (3 and 2): padding is exercised


def cfg(name: str) -> PlannerConfig:
    return PlannerConfig(name=name, iterations=8, guesses=("warm", "coast"))


def run(name, scenes=SCENES, seeds=SEEDS, loop=LOOP, **kw):
    return run_episodes(scenes, cfg(name), seeds=seeds, loop=loop, max_steps=STEPS, **kw)


def comparable(r):
    return r.to_dict(timing=False)


@pytest.fixture(scope="module")
def probing_batch():
    return run("probing")


# --------------------------------------------------------------------------- the loop


def check_finite(r, steps=STEPS):
    assert r.steps == steps and r.truncated and not r.terminated
    for key in ("mean_speed", "mean_jerk", "mean_angular_jerk", "min_distance"):
        assert math.isfinite(getattr(r, key)), key
    n = r.agent_phi.shape[0]
    assert r.phi_mean.shape == (steps + 1, n, 3) and np.isfinite(r.phi_mean).all()
    tr = r.trajectory
    assert tr["ego"].shape == (steps + 1, 4) and tr["agents"].shape == (steps + 1, n, 4)
    assert tr["controls"].shape == (steps, 2) and np.isfinite(tr["controls"]).all()
    assert r.fallbacks == int(tr["fell_back"].sum())
    assert sorted(r.phi2_ranking) == list(range(n))
    assert r.candidate.shape == (steps,) and (r.candidate >= 0).all() and (r.candidate <= n).all()


def test_probing_runs(probing_batch):
    assert [r.scene for r in probing_batch] == SCENES
    for r in probing_batch:
        check_finite(r)
        assert r.planner == "probing" and r.predictor == "glk"
        assert (r.trajectory["info"] > 0).any()  # it did compute information gains
    # the belief moved from its prior
    r = probing_batch[0]
    assert not np.allclose(r.phi_mean[-1], r.phi_mean[0])


@pytest.mark.parametrize("name", ["no_probing", "cc_mpc"])
def test_baselines_run(name):
    (r,) = run(name, scenes=["A.2"], seeds=[0])
    check_finite(r)
    assert r.planner == name
    assert np.all(r.trajectory["info"] == 0)
    assert r.constraint_violation >= 0 and (name == "cc_mpc" or r.constraint_violation == 0)


def assert_close(a, b, path="result"):
    """Equal discrete fields, floats within a relative 1e-4 (nested dicts / lists)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-5), (path, a, b)
    else:
        assert a == b, (path, a, b)


def test_batch_equals_single_runs(probing_batch):
    # A.1 (N = 3) is bit-identical alone and in the batch, and so is B.1 (N = 2) in a
    # batch of its own agent count
    (a1,) = run("probing", scenes=["A.1"], seeds=[0])
    assert comparable(a1) == comparable(probing_batch[0])
    (b1,) = run("probing", scenes=["B.1"], seeds=[1])
    twice = run("probing", scenes=["B.1", "B.1"], seeds=[1, 1])
    assert comparable(twice[0]) == comparable(b1) == comparable(twice[1])
    # padded to N = 3 beside A.1, B.1's solves agree only to rounding (the float32
    # reductions over agents run in another order), and where Adam's best iterate or
    # the choice among the nearly coinciding probing candidates is a near-tie,
    # rounding can flip it (so can the safety check's pass / fail of a row at its
    # margin): measured, the ego 0.36 m and 0.29 m/s apart after 1.5 s of nosing in.
    # Close, not equal
    pad = probing_batch[1]
    assert b1.steps == pad.steps and b1.success == pad.success and b1.collision == pad.collision
    assert np.abs(b1.trajectory["ego"] - pad.trajectory["ego"]).max(0)[:2].max() < 0.5
    assert np.abs(b1.trajectory["ego"] - pad.trajectory["ego"])[:, 3].max() < 0.5


def test_same_seeds_repeat_exactly(probing_batch):
    again = run("probing")
    assert [comparable(r) for r in again] == [comparable(r) for r in probing_batch]


def test_seed_drives_the_belief():
    a, b = run("no_probing", scenes=["A.1", "A.1"], seeds=[0, 1],
               loop=dataclasses.replace(LOOP, reference=ReferenceConfig(candidates="lane")))
    assert not np.array_equal(a.phi_mean[0], b.phi_mean[0])  # different prior draws


# --------------------------------------------------------------------------- fallbacks, early ends


class FlakyPlanner:
    """The real planner, but every third step reports a fallback (braking plan) and
    step 4 of scene 0 returns NaN controls without saying so."""

    def __init__(self, cfg):
        self.inner = Planner(cfg)
        self.cfg = cfg
        self.calls = 0

    def plan(self, ego, reference, prediction, belief=None, agents=None, warm_start=None, candidate_cost=None):
        res = self.inner.plan(ego, reference, prediction, belief, agents, warm_start=warm_start,
                              candidate_cost=candidate_cost)
        k, self.calls = self.calls, self.calls + 1
        d = res.diagnostics
        if k % 3 == 0:
            u, x = braking_plan(ego.state, res.controls.shape[1], 0.1, self.cfg.fallback_decel)
            fell = torch.ones_like(d.fell_back)
            return dataclasses.replace(res, controls=u, states=x, diagnostics=dataclasses.replace(d, fell_back=fell))
        if k == 4:
            u = res.controls.clone()
            u[0] = float("nan")
            return dataclasses.replace(res, controls=u)
        return res


def test_fallbacks_are_counted_and_brake():
    c = cfg("no_probing")
    loop = ClosedLoop(["A.1", "A.3"], c, LOOP, planner=FlakyPlanner(c))
    r0, r1 = loop.run(seeds=[0, 0], max_steps=8)
    flagged = [k % 3 == 0 for k in range(8)]  # steps 0, 3, 6
    assert r1.fallbacks == 3 and list(r1.trajectory["fell_back"]) == flagged
    assert r0.fallbacks == 4 and r0.trajectory["fell_back"][4]
    for r in (r0, r1):
        u = r.trajectory["controls"]
        assert np.isfinite(u).all()
        assert np.allclose(u[r.trajectory["fell_back"]], [-c.fallback_decel, 0.0])


def test_finished_episode_leaves_the_batch():
    loop = ClosedLoop(["A.2", "A.2"], cfg("no_probing"),
                      dataclasses.replace(LOOP, reference=ReferenceConfig(candidates="lane")))
    loop.reset(seeds=[0, 5], max_steps=10)
    u = loop.episodes[0].env.unwrapped
    u.config["scene"] = u.scene.replace(duration=0.5)  # episode 0 times out after 5 steps
    batch = []
    while loop.step():
        batch.append(len(loop.active))
    r0, r1 = loop.results()
    assert r0.steps == 5 and r0.truncated and r1.steps == 10
    assert batch[:5] == [2] * 5 and batch[5:] == [1] * 5
    assert r0.phi_mean.shape[0] == 6 and r1.phi_mean.shape[0] == 11
    (alone,) = run_episodes("A.2", cfg("no_probing"), seeds=[5], max_steps=10,
                            loop=dataclasses.replace(LOOP, reference=ReferenceConfig(candidates="lane")))
    # the batch shrinks from 2 rows to 1 mid-episode: float32 reductions may round differently
    assert_close(comparable(alone), comparable(r1))


# --------------------------------------------------------------------------- pieces


def test_gap_candidates():
    state0 = torch.tensor([[57.0, 0.0, 0.0, 6.0]], dtype=torch.float64)
    agents = torch.tensor([[[50.0, 4.0, 0.0, 6.0], [64.0, 4.0, 0.0, 6.0], [0.0, 0.0, 0.0, 0.0]]],
                          dtype=torch.float64)
    mask = torch.tensor([[True, True, False]])
    rc = ReferenceConfig(ahead_of_leader=True)
    ref, valid = gap_references(state0, agents, mask, 25, 0.1, 4.0, rc, 6.0, origin_y=0.0)
    assert ref.shape == (1, 4, 26, 4) and valid.tolist() == [[True, True, True, False]]
    # by default the slot ahead of the leader is not offered: that candidate repeats candidate 0
    dflt, dvalid = gap_references(state0, agents, mask, 25, 0.1, 4.0, ReferenceConfig(), 6.0, origin_y=0.0)
    assert dvalid.tolist() == [[True, True, False, False]] and torch.equal(dflt[0, 2], dflt[0, 0])
    assert torch.equal(dflt[0, :2], ref[0, :2])
    assert torch.allclose(ref[0, :, 0, :2], state0[0, :2].expand(4, 2))  # every candidate starts at the ego
    assert torch.equal(ref[0, 3], ref[0, 0])  # an invalid candidate repeats candidate 0
    plain = lane_reference(state0, 25, 0.1, 6.0, 4.0)
    assert torch.allclose(ref[0, 1], plain[0])  # the ego sits at its gap's midpoint: the plain reference
    # behind agent 0 (slot at x = 40 now) / ahead of agent 1 (x = 74): pursued at the slot's
    # speed -/+ approach_speed, so 17 m off; that far out of line, in the ego's own lane
    v = ref[0, :3, :-1, 3]
    assert torch.allclose(v[0], torch.tensor(6.0 - rc.approach_speed, dtype=torch.float64))
    assert torch.allclose(v[2], torch.tensor(6.0 + rc.approach_speed, dtype=torch.float64))
    assert torch.allclose(ref[0, [0, 2], :, 1], torch.tensor(0.0, dtype=torch.float64))
    assert torch.allclose(ref[0, [0, 2], :, 2], torch.tensor(0.0, dtype=torch.float64))
    # once in line with its slot a candidate moves over: ego 2 m behind the middle slot
    near = gap_references(state0 + torch.tensor([[-2.0, 0, 0, 0]], dtype=torch.float64), agents, mask, 25, 0.1, 4.0,
                          rc, 6.0, origin_y=0.0)[0]
    assert near[0, 1, -1, 1] > 3.0 and (near[0, 1, :-1, 3] > 6.0).all()
    none, valid = gap_references(state0, agents, torch.zeros_like(mask), 25, 0.1, 4.0, rc, 6.0)
    assert not valid.any() and torch.equal(none, plain[:, None].expand(1, 4, 26, 4))
    # a slot far behind is approached by slowing down, never by reversing
    far = agents.clone()
    far[0, :2, 0] -= 60.0
    far[0, :2, 3] = 1.0
    far_ref, valid = gap_references(state0, far, mask, 25, 0.1, 4.0, rc, 6.0, origin_y=0.0)
    assert valid[0, :3].all() and (far_ref[..., 3] >= 0).all() and (far_ref[..., 3] <= rc.max_speed).all()
    assert (far_ref[..., 1:, 0] >= far_ref[..., :-1, 0]).all() and (far_ref[..., 2].abs() < 1e-6).all()


def test_probing_candidates_nose_in_where_the_ego_is():
    # ego beside the gap between agents 1 and 2 of three; row 0 probing, row 1 not
    state0 = torch.tensor([[71.0, 0.0, 0.0, 6.0]] * 2, dtype=torch.float64)
    agents = torch.tensor([[[50.0, 4.0, 0.0, 6.0], [64.0, 4.0, 0.0, 5.0], [78.0, 4.0, 0.0, 6.0]]] * 2,
                          dtype=torch.float64)
    mask = torch.ones(2, 3, dtype=torch.bool)
    rc = ReferenceConfig(probe_lateral=0.6)
    ref, valid = gap_references(state0, agents, mask, 25, 0.1, 4.0, rc, 6.0, origin_y=0.0,
                                probing=torch.tensor([True, False]))
    alone = gap_references(state0[1:], agents[1:], mask[1:], 25, 0.1, 4.0, rc, 6.0, origin_y=0.0)[0]
    assert torch.equal(ref[1:], alone)  # the non-probing row is the plain gap reference
    slots, _ = gap_slots(agents[:1], mask[:1], 4.0, 25, 0.1, rc)
    v_slot = (slots[0, :3, 1:] - slots[0, :3, :-1]) / 0.1
    # while probing: no pursuit (each candidate at its slot's own speed, none braking
    # for the gaps behind), and every one aims 0.6 of the way to the target lane
    assert torch.allclose(ref[0, :3, :-1, 3], v_slot)
    # (over the distance the plain reference covers in lateral_time: the candidate whose
    # slot moves at 6 m/s, behind agent 0, gets there at the horizon's end, the slower ones not yet)
    assert torch.allclose(ref[0, 0, -1, 1], torch.tensor(0.6 * 4.0, dtype=torch.float64))
    assert (ref[0, :3, :, 1] <= 0.6 * 4.0 + 1e-9).all() and (ref[0, 1:3, -1, 1] > 2.0).all()
    # not probing, the candidate behind the last vehicle slows down and keeps to its lane
    assert (ref[1, 0, :-1, 3] < 6.0 - 1.0).all() and torch.allclose(ref[1, 0, :, 1], torch.zeros(26, dtype=torch.float64))
    with pytest.raises(ConfigError, match="probe_lateral"):
        ReferenceConfig(probe_lateral=1.5)


def test_belief_favours_the_particle_that_explains_the_motion():
    # one agent, two modes: 'keep' ahead along x, 'left' towards the ego (y = 0);
    # particle 0 cares about distance (φ2 high) and so prefers 'keep', particle 1 does not
    B, N, K, T, M = 1, 1, 2, 5, 2
    t = torch.arange(1, T + 1, dtype=torch.float64) * 0.1
    keep = torch.stack([10.0 + 6 * t, torch.full_like(t, 4.0)], -1)
    left = torch.stack([10.0 + 6 * t, 4.0 - 8 * t], -1)
    means = torch.stack([keep, left])[None, None]
    covs = (0.1 * torch.eye(2, dtype=torch.float64)).expand(B, N, K, T, 2, 2).clone()
    probs = torch.tensor([[[0.5, 0.5]]], dtype=torch.float64)
    pred = GaussianMixture(means, covs, probs, torch.ones(1, 1, dtype=torch.bool))
    agents = AgentReference(speed=torch.tensor([[6.0]], dtype=torch.float64), path=keep[None, None].clone())
    ego = torch.stack([10.0 + 6 * t, torch.zeros_like(t)], -1)[None]
    belief = ParticleBelief(torch.tensor([[[[0.3, 2.0, 0.0], [0.3, 0.0, 0.0]]]], dtype=torch.float64),
                            torch.log(torch.full((1, 1, M), 0.5, dtype=torch.float64)))
    g = [torch.Generator().manual_seed(0)]
    new, step = update_belief(belief, pred, agents, ego, keep[None, None, 0], torch.ones(1, 1, dtype=torch.bool),
                              BeliefConfig(resample_threshold=0.0, switch_rate=0.0), ObjectiveConfig(), g)
    w = new.log_weights.exp()[0, 0]
    assert w[0] > w[1] and step.updated.all() and not step.resampled.any()
    new, _ = update_belief(belief, pred, agents, ego, left[None, None, 0], torch.ones(1, 1, dtype=torch.bool),
                           BeliefConfig(resample_threshold=0.0, switch_rate=0.0), ObjectiveConfig(), g)
    w = new.log_weights.exp()[0, 0]
    assert w[1] > w[0]
