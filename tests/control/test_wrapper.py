"""ProbingWrapper: a gymnasium wrapper whose step() drives highway-env with the
probing planner (step(None) under other gymnasium wrappers), and step(action)
applies the given action while the planner plans in shadow mode."""
from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from torchprobe.config import PlannerConfig
from torchprobe.control import ProbingController, ProbingWrapper, make_stock_env

FAST = PlannerConfig(iterations=5, guesses=("warm", "coast"))
KEYS = {"planned", "applied", "shadow", "controls", "phi", "agent_mask", "fell_back", "fallback_reason",
        "safety_intervened", "progress", "timing"}


def test_step_is_the_controllers_action_and_reports_it():
    """Under RecordEpisodeStatistics: the wrapper's actions are a bare controller's
    on the same seed, step by step, and info says what the planner did."""
    env = gymnasium.wrappers.RecordEpisodeStatistics(ProbingWrapper(make_stock_env("highway-v0"), FAST,
                                                                    num_agents=4))
    env.reset(seed=3)
    bare_env = make_stock_env("highway-v0")
    bare_env.reset(seed=3)
    bare = ProbingController(FAST, num_agents=4)
    bare.reset(bare_env, seed=3)  # the wrapper seeds the belief with the env's seed
    for _ in range(8):
        _, _, term, trunc, info = env.step(None)  # None: the planner's action (outer wrappers need one)
        expected = bare.act(bare_env)
        bare_env.step(expected)
        rep = info["torchprobe"]
        assert KEYS <= set(rep) and not rep["shadow"] and not rep["fell_back"]
        np.testing.assert_array_equal(rep["planned"], expected)
        np.testing.assert_array_equal(rep["applied"], expected)
        assert rep["phi"].shape == (4, 3) and np.isfinite(rep["phi"]).all()
        assert not (term or trunc)
    assert not env.unwrapped.vehicle.crashed
    assert np.allclose(env.unwrapped.vehicle.position, bare_env.unwrapped.vehicle.position)
    env.close()
    bare_env.close()


def test_given_action_is_applied_and_the_planner_shadows_it():
    env = ProbingWrapper(make_stock_env("highway-v0"), FAST, num_agents=4)
    env.reset(seed=0)
    v0 = float(env.unwrapped.vehicle.speed)
    brake = np.array([-1.0, 0.0], dtype=np.float32)
    for _ in range(10):
        _, _, _, _, info = env.step(brake)
        rep = info["torchprobe"]
        assert rep["shadow"] and np.array_equal(rep["applied"], brake)
        assert rep["planned"].shape == (2,) and np.isfinite(rep["planned"]).all()
    # the env got the braking actions (the planner would keep speed on an open highway lane)
    assert float(env.unwrapped.vehicle.speed) < v0 - 3.0
    assert rep["planned"][0] > brake[0]
    env.close()


def test_reset_restarts_the_controller():
    env = ProbingWrapper(make_stock_env("highway-v0"), FAST, num_agents=2)
    env.reset(seed=0)
    env.step()
    first = env.controller.route
    env.reset(seed=1)
    assert env.controller.route is not first and env.controller.last is None


def test_controller_or_its_arguments_not_both():
    with pytest.raises(ValueError, match="controller"):
        ProbingWrapper(make_stock_env("highway-v0"), FAST, controller=ProbingController(FAST))
