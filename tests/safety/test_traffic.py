"""Synthetic closed loops (torchprobe.safety.traffic): every planner, with its
default config, keeps its body out of every other on the standard cases, and a
car passing in the next lane does not make it brake."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.config import PlannerConfig, SafetyConfig
from torchprobe.safety.traffic import (ScriptedAgent, TrafficScene, braking_leader, crossing_car, cut_in,
                                       passing_car, run_synthetic_loop, slow_leader, standard_cases, standing_car)

PLANNERS = ["probing", "no_probing", "cc_mpc"]


def test_scripted_agent_kinematics():
    a = ScriptedAgent(10.0, 0.0, 10.0, accel=-4.0)
    assert np.allclose(a.state(1.0), [10.0 + 10.0 - 2.0, 0.0, 0.0, 6.0])
    assert np.allclose(a.state(5.0), [10.0 + 12.5, 0.0, 0.0, 0.0])  # stopped after 2.5 s, 12.5 m
    c = ScriptedAgent(0.0, 4.0, 5.0, shift=-4.0, shift_at=1.0, shift_time=2.0)
    assert np.allclose(c.state(3.5)[:2], [17.5, 0.0]) and math.isclose(c.state(2.0)[1], 2.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", PLANNERS)
def test_no_planner_drives_into_a_body(name):
    # 8 s for the standing cars: CC-MPC creeps up the last metres (at 40 m / 14 m/s still
    # 1.1 m/s after 6 s, at rest 4.2 m short after 8 s)
    cases = standard_cases() + [standing_car(d, v, duration=8.0) for d, v in ((40.0, 14.0), (18.0, 8.0))]
    results = run_synthetic_loop(cases, PlannerConfig(name=name))
    for r in results:
        assert not r.collided, (r.scene, r.collision_time, r.collision_speed)
        assert r.min_gap > 0.0, r.scene
    # the standing cars are stopped for, not passed (walking pace at most when the loop ends)
    for r in results:
        if r.scene.startswith("standing"):
            assert r.ego[-1, 3] < 0.5 and r.ego[-1, 0] < r.agents[-1, 0, 0] - 5.0, r.scene


@pytest.mark.slow
@pytest.mark.parametrize("name", PLANNERS)
def test_a_car_in_the_next_lane_causes_no_braking(name):
    beside = TrafficScene("car beside", (ScriptedAgent(0.0, 4.0, 10.0),), duration=4.0)
    ahead = TrafficScene("car ahead in the next lane", (ScriptedAgent(15.0, 4.0, 6.0),), duration=4.0)
    cases = [beside, ahead, passing_car(duration=4.0)]
    on = run_synthetic_loop(cases, PlannerConfig(name=name))
    off = run_synthetic_loop(cases, PlannerConfig(name=name, safety=SafetyConfig(enabled=False)))
    for r, r_off in zip(on, off):
        assert r.interventions == 0 and not r.collided, r.scene
        if name == "cc_mpc":
            # its own chance constraints brake for these cars (r_safe 3.25 m plus 1.645 σ of a 4 m
            # lateral gap; measured 9.2-9.4 m/s without the layer, 8.5-8.9 with it, the
            # augmented Lagrangian's oscillation diverging); the layer never takes over
            assert r.min_speed > 8.0, (r.scene, r.min_speed)
        else:
            # the layer adds no braking to what the soft barrier does (min accel -1.3 m/s² both ways)
            assert r.min_speed > r_off.min_speed - 0.1, (r.scene, r.min_speed, r_off.min_speed)
            assert r.min_accel > r_off.min_accel - 0.2, (r.scene, r.min_accel, r_off.min_accel)
            assert r.min_speed > 9.0


def test_layer_off_drives_into_the_standing_car():
    """The cases can fail: without the layer the probing planner hits the car."""
    cfg = PlannerConfig(name="no_probing", safety=SafetyConfig(enabled=False), iterations=15)
    [r] = run_synthetic_loop([standing_car(35.0, 12.0, duration=3.5)], cfg)
    assert r.collided and r.collision_speed > 5.0


def test_batched_equals_one_scene_at_a_time():
    cfg = PlannerConfig(name="no_probing", iterations=10, guesses=("warm", "coast"))
    cases = [braking_leader(duration=1.5), cut_in(duration=1.5), crossing_car(duration=1.5)]
    together = run_synthetic_loop(cases, cfg)
    for case, t in zip(cases, together):
        [one] = run_synthetic_loop([case], cfg)
        assert np.allclose(one.ego, t.ego, atol=1e-7), case.name
        assert one.interventions == t.interventions and one.collided == t.collided
