"""The planning pipeline that ClosedLoop and ProbingController share
(torchprobe/runner/pipeline.py): rows are independent (B = 2 equals two B = 1
pipelines: the controller runs one row, the closed loop many), an excluded slot
keeps its belief, a non-finite plan becomes braking, and bad set-ups are refused.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

from torchprobe.config import BeliefConfig, PlannerConfig
from torchprobe.control import ProbingController
from torchprobe.envs import make_env
from torchprobe.envs.observe import HistoryBuffer, observe, stack_observations
from torchprobe.planner import Planner
from torchprobe.predictors import make_predictor
from torchprobe.runner import ClosedLoop, LoopConfig, to_observation
from torchprobe.runner.pipeline import PlanningPipeline
from torchprobe.synthetic import straight_reference

CFG = PlannerConfig(name="probing", iterations=6, guesses=("warm", "coast"))
BELIEF = BeliefConfig(num_particles=16)
T, DT = CFG.objective.horizon, CFG.objective.dt


def _pipeline(planner=None, **kw):
    return PlanningPipeline(planner or Planner(CFG), make_predictor("glk_speed", horizon=T, dt=DT), BELIEF, **kw)


def _envs(seeds):
    envs = [make_env("A.1") for _ in seeds]
    for e, s in zip(envs, seeds):
        e.reset(seed=s)
    return envs, [HistoryBuffer(3, 10) for _ in seeds]


def _observe(envs, buffers):
    return to_observation(stack_observations([observe(e.unwrapped, b) for e, b in zip(envs, buffers)]),
                          torch.float64)


def _drive(pipe, seeds, steps=4):
    """Run the pipeline on A.1 episodes (one row per seed) along their current lane;
    returns the controls (steps, B, 2) and the final belief."""
    envs, buffers = _envs(seeds)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    rows = pipe.initial_state(3, gens)
    sent = []
    for _ in range(steps):
        obs = _observe(envs, buffers)
        pred = pipe.predict(rows, obs)
        pipe.update(rows, obs, pred, gens)
        ref = straight_reference(obs.ego, T, DT, obs.ego[:, 3], obs.ego[:, 1])
        step = pipe.plan(rows, obs, pred.out.mixture, ref, 20.0)
        pipe.commit(rows, step)
        u0 = step.controls[:, 0]
        sent.append(u0)
        for e, (a, w) in zip(envs, u0.tolist()):
            e.step(e.unwrapped.action_from_controls(a, w))
    return torch.stack(sent), rows.belief


def test_rows_are_independent():
    """B = 2 gives each row what B = 1 gives it alone: the controller's one-row
    pipeline and the closed loop's batch run the same algorithm."""
    both, belief = _drive(_pipeline(dtype=torch.float64), [0, 5])
    for i, s in enumerate([0, 5]):
        one, b1 = _drive(_pipeline(dtype=torch.float64), [s])
        torch.testing.assert_close(both[:, i], one[:, 0], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(belief.particles[i], b1.particles[0], atol=1e-6, rtol=1e-6)


def test_excluded_slot_keeps_its_belief():
    pipe = _pipeline(dtype=torch.float64)
    envs, buffers = _envs([0])
    gens = [torch.Generator().manual_seed(0)]
    rows = pipe.initial_state(3, gens)
    obs = _observe(envs, buffers)
    pred = pipe.predict(rows, obs)
    pipe.update(rows, obs, pred, gens)
    ref = straight_reference(obs.ego, T, DT, obs.ego[:, 3], obs.ego[:, 1])
    pipe.commit(rows, pipe.plan(rows, obs, pred.out.mixture, ref, 20.0))
    for _ in range(2):
        envs[0].step(envs[0].unwrapped.action_from_controls(0.0, 0.0))
    before = rows.belief.particles.clone(), rows.belief.log_weights.clone()
    obs = _observe(envs, buffers)
    exclude = torch.tensor([[True, False, False]])
    pipe.update(rows, obs, pipe.predict(rows, obs), gens, exclude=exclude)
    assert torch.equal(rows.belief.particles[0, 0], before[0][0, 0])
    assert torch.equal(rows.belief.log_weights[0, 0], before[1][0, 0])
    assert not torch.equal(rows.belief.log_weights[0, 1:], before[1][0, 1:])  # the others were updated


class _NaNPlanner(Planner):
    def plan(self, *args, **kw):
        res = super().plan(*args, **kw)
        u = res.controls.clone()
        u[1] = float("nan")  # row 1 only
        return dataclasses.replace(res, controls=u)


def test_non_finite_plan_brakes_and_is_flagged():
    pipe = _pipeline(_NaNPlanner(CFG), dtype=torch.float64)
    envs, buffers = _envs([0, 1])
    gens = [torch.Generator().manual_seed(s) for s in (0, 1)]
    rows = pipe.initial_state(3, gens)
    obs = _observe(envs, buffers)
    pred = pipe.predict(rows, obs)
    ref = straight_reference(obs.ego, T, DT, obs.ego[:, 3], obs.ego[:, 1])
    step = pipe.plan(rows, obs, pred.out.mixture, ref, 20.0)
    assert step.non_finite.tolist() == [False, True] and step.fell_back.tolist() == [False, True]
    assert torch.isfinite(step.controls).all() and torch.isfinite(step.states).all()
    decel = min(abs(CFG.fallback_decel), -CFG.accel_bounds[0])
    assert torch.allclose(step.controls[1], torch.tensor([-decel, 0.0], dtype=torch.float64).expand(T, 2))
    pipe.commit(rows, step)
    assert torch.isfinite(rows.warm).all() and rows.prev_path.shape == (2, T, 2)


def test_refuses_a_predictor_of_another_horizon_and_a_planner_without_config():
    with pytest.raises(ValueError, match="predictor: horizon 10"):
        PlanningPipeline(Planner(CFG), make_predictor("glk", horizon=10, dt=DT), BELIEF)

    class Bare:
        def plan(self, *a, **k):
            raise AssertionError

    with pytest.raises(ValueError, match="planner_cfg"):
        PlanningPipeline(Bare(), make_predictor("glk", horizon=T, dt=DT), BELIEF)
    assert PlanningPipeline(Bare(), make_predictor("glk", horizon=T, dt=DT), BELIEF, planner_cfg=CFG).cfg is CFG


def test_mode_probs_follow_the_planner():
    """'auto': the belief's mode probabilities for the planners that keep a belief, the
    predictor's for cc_mpc (as in ClosedLoop and ProbingController, which both use it)."""
    for name, expected in (("probing", True), ("no_probing", True), ("cc_mpc", False)):
        c = dataclasses.replace(CFG, name=name)
        assert _pipeline(Planner(c)).belief_probs is expected
        assert ClosedLoop("A.1", c, LoopConfig(belief=BELIEF)).pipeline.belief_probs is expected
        assert ProbingController(c).pipeline.belief_probs is expected
    assert _pipeline(mode_probs="predictor").belief_probs is False
