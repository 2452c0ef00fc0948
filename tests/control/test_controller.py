"""ProbingController on highway-env's own environments (torchprobe.control).

Fast tests: the config, the action mapping against highway-env's own vehicle
models, padding (0, 1, more than N agents), slots across vehicles that come and
go, the reference along a curved lane, the fallbacks. Slow ones: short episodes
of highway-v0, roundabout-v0 and intersection-v1 (collision, progress, actions).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.config import ConfigError, PlannerConfig
from torchprobe.control import (ControllerConfig, ProbingController, RouteTracker, action_from_controls,
                                assign_slots, make_stock_env, stock_config)
from torchprobe.control.road import route_reference_candidates
from torchprobe.runner.config import LoopConfig

#: A small planner: the fast tests check plumbing, not plan quality.
FAST = PlannerConfig(iterations=5, guesses=("warm", "coast"))


@pytest.fixture(autouse=True)
def _idm_constants():
    """intersection envs rewrite IDMVehicle's class constants for the whole process
    (highway-env's _make_vehicles); put them back so that test order does not matter."""
    from highway_env.vehicle.behavior import IDMVehicle

    saved = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}
    yield
    for k, v in saved.items():
        setattr(IDMVehicle, k, v)


def _env(env_id, seed=0, **overrides):
    env = make_stock_env(env_id, **overrides)
    env.reset(seed=seed)
    return env


# --------------------------------------------------------------------------- config


def test_config_defaults_are_the_closed_loops():
    c, loop = ControllerConfig(), LoopConfig()
    assert (c.predictor, c.history_length, c.belief, c.mode_probs, c.prefill_history) == (
        loop.predictor, loop.history_length, loop.belief, loop.mode_probs, loop.prefill_history)
    assert c.speed_fractions == loop.reference.route_speeds and c.speed_accel == loop.reference.route_accel


@pytest.mark.parametrize("bad", [dict(num_agents=-1), dict(history_length=1), dict(yaw_rate_margin=0.0),
                                 dict(speed_fractions=()), dict(desired_speed=-3.0), dict(track_capacity=2),
                                 dict(dtype="float16"), dict(max_lateral_accel=float("nan"))])
def test_config_checks_itself(bad):
    with pytest.raises(ConfigError):
        ControllerConfig(**bad)


def test_unknown_option_names_the_field():
    with pytest.raises(ConfigError, match="num_agent.*did you mean 'num_agents'"):
        ProbingController(FAST, num_agent=3)


def test_reference_frame_for_routes_in_any_direction():
    ctrl = ProbingController(FAST)
    assert ctrl.planner_cfg.objective.utility.frame == "reference"
    kept = ProbingController(FAST, utility_frame="planner")
    assert kept.planner_cfg.objective.utility.frame == FAST.objective.utility.frame


# --------------------------------------------------------------------------- stock envs


def test_stock_roundabout_makes_without_a_deprecation_warning():
    """torchprobe/roundabout-v0 mirrors highway-env's roundabout-v0; gymnasium's "v1 is
    newer" warning does not apply to it and is not shown."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        make_stock_env("roundabout-v0").close()


def test_stock_config_keeps_an_envs_own_continuous_action():
    assert stock_config("highway-v0")["action"] == {"type": "ContinuousAction"}
    own = stock_config("intersection-v1")["action"]
    assert own["type"] == "ContinuousAction" and own["dynamical"] is True
    assert stock_config("intersection-v1", dynamical=False)["action"]["dynamical"] is False
    # two-way and u-turn observe a time-to-collision grid over a discrete-action ego's target speeds
    assert stock_config("u-turn-v0")["observation"] == {"type": "Kinematics"}
    assert "observation" not in stock_config("highway-v0")
    cfg = stock_config("roundabout-v0", duration=5)
    assert (cfg["policy_frequency"], cfg["simulation_frequency"], cfg["duration"]) == (10, 20, 5)


@pytest.mark.parametrize("env_id", ["roundabout-v0", "roundabout-v1", "merge-v0", "merge-generic-v0", "merge-generic-v1",
                                    "roundabout-generic-v0", "roundabout-generic-v1", "two-way-v0", "u-turn-v1"])
def test_fixed_reward_envs_run_with_continuous_actions(env_id):
    env = _env(env_id)  # the stock classes raise inside reset() already
    for _ in range(3):
        _, reward, *_ = env.step(np.array([0.0, 0.0], dtype=np.float32))
        assert math.isfinite(reward)
    env.close()


def test_two_way_speed_reward_is_the_speed_over_the_discrete_target_speeds():
    env = _env("two-way-v0")
    ego = env.unwrapped.vehicle
    for speed, expected in [(20.0, 0.0), (25.0, 0.5), (30.0, 1.0), (35.0, 1.0), (10.0, 0.0)]:
        ego.speed = speed
        assert env.unwrapped._rewards(None)["high_speed_reward"] == pytest.approx(expected)
    env.close()


@pytest.mark.parametrize("env_id", ["parking-parked-v0", "parking-ActionRepeat-v0", "lane-keeping-v0"])
def test_classes_without_a_config_or_render_mode_argument_are_configured(env_id):
    """Their constructors take no ``config`` (the parkings) or no ``render_mode`` (lane
    keeping): made without it, configured, and the controller drives them."""
    env = make_stock_env(env_id, render_mode="rgb_array")
    assert env.unwrapped.config["policy_frequency"] == 10
    assert env.unwrapped.config["action"]["type"] == "ContinuousAction"
    env.reset(seed=0)
    ctrl = ProbingController(FAST, num_agents=2)
    for _ in range(3):
        action = ctrl.act(env)
        assert action.shape == env.action_space.shape and np.all(np.isfinite(action))
        env.step(action)
    assert ctrl.last_fallback is None
    assert env.render().ndim == 3
    env.close()


def test_a_multi_agent_env_is_refused_unless_it_controls_one_vehicle():
    with pytest.raises(ValueError, match="intersection-multi-agent-v2 controls 2 vehicles.*controlled_vehicles=1"):
        make_stock_env("intersection-multi-agent-v2")
    env = _env("intersection-multi-agent-v2", controlled_vehicles=1)
    ctrl = ProbingController(FAST, num_agents=2)
    for _ in range(3):
        env.step(ctrl.act(env))
    assert len(env.unwrapped.controlled_vehicles) == 1 and ctrl.last_fallback is None
    env.close()


def test_a_1_hz_env_is_refused_with_the_fix():
    import gymnasium as gym

    env = gym.make("highway-v0", config={"action": {"type": "ContinuousAction"}})  # 1 Hz policy, 15 Hz simulation
    env.reset(seed=0)
    with pytest.raises(ValueError, match="policy_frequency 10"):
        ProbingController(FAST).reset(env)


def test_a_discrete_action_env_is_refused():
    import gymnasium as gym

    env = gym.make("highway-v0")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="ContinuousAction"):
        ProbingController(FAST).reset(env)


def test_an_unknown_destination_is_refused():
    env = _env("roundabout-v0")
    with pytest.raises(ValueError, match="not a node"):
        ProbingController(FAST, destination="nowhere").reset(env)


# --------------------------------------------------------------------------- action mapping


@pytest.mark.parametrize("accel, yaw_rate", [(1.0, 0.2), (-2.0, -0.3), (2.5, 0.45), (0.0, 0.0), (-4.0, 0.1)])
def test_mapping_inverts_the_kinematic_bicycle(accel, yaw_rate):
    """highway-v0's ego (Vehicle.step): over one env.step the heading turns by ω dt
    and the speed changes by a dt, as asked (float32 actions: 1e-6)."""
    env = _env("highway-v0", vehicles_count=0)
    ego = env.unwrapped.vehicle
    ego.speed = 10.0
    h0, v0 = ego.heading, ego.speed
    env.step(action_from_controls(env, accel, yaw_rate))
    assert (ego.heading - h0) / 0.1 == pytest.approx(yaw_rate, abs=1e-5)
    assert (ego.speed - v0) / 0.1 == pytest.approx(accel, abs=1e-5)


def test_mapping_uses_the_envs_action_ranges():
    """intersection-v1 steers within ±60° and accelerates within ±5 m/s²: the same
    command maps to another normalised action than on highway-v0 (±45°)."""
    hw, ix = _env("highway-v0", vehicles_count=0), _env("intersection-v1", spawn_probability=0.0)
    for env in (hw, ix):
        env.unwrapped.vehicle.speed = 5.0
    a_hw, a_ix = action_from_controls(hw, 1.0, 0.4), action_from_controls(ix, 1.0, 0.4)
    assert a_hw[0] == pytest.approx(a_ix[0]) == pytest.approx(0.2)
    assert a_ix[1] == pytest.approx(a_hw[1] * 45 / 60, rel=1e-5)


def test_mapping_on_the_dynamical_bicycle_reaches_the_yaw_rate():
    """intersection-v1's ego is highway-env's BicycleVehicle (tyre forces, yaw inertia):
    the kinematic inverse gives the asked yaw rate in steady state within 5 % (it is
    a neutral-steer car), after a lag (measured: 85 % of it after one step at 8 m/s)."""
    env = _env("intersection-v1", spawn_probability=0.0, initial_vehicle_count=0)
    ego = env.unwrapped.vehicle
    for v, w in ((8.0, 0.2), (8.0, -0.3), (3.0, 0.4)):
        env.reset(seed=0)
        ego = env.unwrapped.vehicle
        ego.speed = v
        for _ in range(10):
            env.step(action_from_controls(env, 0.0, w))
        assert ego.yaw_rate == pytest.approx(w, rel=0.05)


def test_mapping_never_reverses_and_stays_in_bounds():
    env = _env("highway-v0", vehicles_count=0)
    ego = env.unwrapped.vehicle
    ego.speed = 0.2
    env.step(action_from_controls(env, -5.0, 0.0))
    assert abs(ego.speed) < 1e-6  # held at a stop, not reversed (highway-env alone would reach -0.3 m/s)
    assert action_from_controls(env, 0.0, 0.5)[1] == 0.0  # at a standstill: no steering
    rng = np.random.default_rng(0)
    for a, w, v in zip(rng.normal(0, 20, 50), rng.normal(0, 5, 50), rng.uniform(0, 30, 50)):
        ego.speed = v
        act = action_from_controls(env, a, w)
        assert act.dtype == np.float32 and act.shape == (2,) and np.all(np.abs(act) <= 1.0)
    assert np.all(np.isfinite(action_from_controls(env, math.nan, math.inf)))


# --------------------------------------------------------------------------- agents and padding


def _only(env, count):
    """Keep the ego and the ``count`` agents nearest to it."""
    u = env.unwrapped
    others = sorted((v for v in u.road.vehicles if v is not u.vehicle),
                    key=lambda v: np.linalg.norm(v.position - u.vehicle.position))
    u.road.vehicles = [u.vehicle] + others[:count]


@pytest.mark.parametrize("count", [0, 1, 30])
def test_padding_never_raises(count):
    env = _env("highway-v0", vehicles_count=30)
    _only(env, count)
    ctrl = ProbingController(FAST, num_agents=4, raise_errors=True)
    for _ in range(3):
        action = ctrl.act(env)
        assert np.all(np.abs(action) <= 1.0) and np.all(np.isfinite(action))
        env.step(action)
    ctrl.act(env)
    last = ctrl.last
    assert int(last.agent_mask.sum()) == min(count, 4)
    assert last.phi.shape == (4, 3) and np.all(np.isfinite(last.phi))
    assert last.result is not None and not last.fell_back
    u = env.unwrapped
    if count > 4:  # the four nearest, nobody further
        d = sorted(np.linalg.norm(v.position - u.vehicle.position) for v in u.road.vehicles if v is not u.vehicle)
        got = sorted(np.linalg.norm(v.position - u.vehicle.position) for v in last.agents if v is not None)
        np.testing.assert_allclose(got, d[:4])


def test_zero_agent_slots():
    env = _env("highway-v0", vehicles_count=5)
    ctrl = ProbingController(FAST, num_agents=0, raise_errors=True)
    action = ctrl.act(env)
    assert np.all(np.abs(action) <= 1.0) and ctrl.last.phi.shape == (0, 3)


def test_more_agents_than_the_history_buffer_holds():
    """HistoryBuffer keeps the nearest when more vehicles than slots are on the road
    (it raised 'more than N agents on the road')."""
    from torchprobe.envs.observe import HistoryBuffer

    env = _env("highway-v0", vehicles_count=30)
    u = env.unwrapped
    buf = HistoryBuffer(5, 3)
    buf.record_env(u)
    kept = [v for v in buf.vehicles if v is not None]
    d = sorted(np.linalg.norm(v.position - u.vehicle.position) for v in u.road.vehicles if v is not u.vehicle)
    assert len(kept) == 5
    assert max(np.linalg.norm(v.position - u.vehicle.position) for v in kept) == pytest.approx(d[4])


def test_assign_slots_is_stable():
    a, b, c, d = object(), object(), object(), object()
    slots, changed = assign_slots([None, None, None], [a, b])
    assert slots == [a, b, None] and changed == [True, True, False]
    slots, changed = assign_slots(slots, [c, b])  # a left: c takes its slot, b keeps its own
    assert slots == [c, b, None] and changed == [True, False, False]
    slots, changed = assign_slots(slots, [d, c, b])
    assert slots == [c, b, d] and changed == [False, False, True]


def test_agents_keep_their_slot_and_vehicles_leave_cleanly():
    """A vehicle keeps its slot while it stays among the N nearest; one taken off the
    road frees its slot without a raise."""
    env = _env("highway-v0", vehicles_count=10)
    ctrl = ProbingController(FAST, num_agents=3, raise_errors=True)
    env.step(ctrl.act(env))
    first = list(ctrl.last.agents)
    ctrl.act(env)  # same simulation step: same vehicles, same slots
    assert all(a is b for a, b in zip(ctrl.last.agents, first))
    gone = first[0]
    u = env.unwrapped
    u.road.vehicles = [v for v in u.road.vehicles if v is not gone]
    env.step(ctrl.act(env))
    assert all(v is not gone for v in ctrl.last.agents) and ctrl.last_fallback is None
    assert all(a is b for a, b in zip(ctrl.last.agents[1:], first[1:]) if b in u.road.vehicles)


def test_history_is_kept_beyond_the_nearest():
    """Every vehicle's history is recorded, not only the N nearest's: one that comes
    within the N nearest brings its observed past (here: N = 1, and the second
    nearest has all its steps)."""
    env = _env("highway-v0", vehicles_count=10)
    ctrl = ProbingController(FAST, num_agents=1, prefill_history=False, raise_errors=True)
    for _ in range(4):
        env.step(ctrl.act(env))
    ctrl.act(env)
    u = env.unwrapped
    hist, mask, _ = ctrl.buffer.arrays()
    others = [v for v in u.road.vehicles if v is not u.vehicle]
    second = sorted(others, key=lambda v: np.linalg.norm(v.position - u.vehicle.position))[1]
    slot = next(i for i, v in enumerate(ctrl.buffer.vehicles) if v is second)
    assert second not in ctrl.last.agents and mask[slot].sum() == 5
    np.testing.assert_allclose(hist[slot, -1, :2], second.position)


def test_a_returning_agent_gets_its_belief_back():
    env = _env("highway-v0", vehicles_count=10)
    ctrl = ProbingController(FAST, num_agents=2, raise_errors=True)
    env.step(ctrl.act(env))
    agent = ctrl.last.agents[0]
    saved = ctrl.belief.particles[0, 0].clone()
    # make it the farthest vehicle for one step (moved far ahead), then bring it back
    home = agent.position.copy()
    agent.position = home + np.array([500.0, 0.0])
    env.unwrapped.steps += 1  # a new simulation step for the history without simulating
    ctrl.act(env)
    assert all(v is not agent for v in ctrl.last.agents)
    agent.position = home
    env.unwrapped.steps += 1
    ctrl.act(env)
    i = [k for k, v in enumerate(ctrl.last.agents) if v is agent]
    assert i, "the agent is back among the nearest"
    torch.testing.assert_close(ctrl.belief.particles[0, i[0]], saved)


def test_spawned_and_removed_vehicles_in_the_intersection():
    """intersection-v1 spawns vehicles every step and removes those that leave: no raise."""
    env = _env("intersection-v1", seed=1)
    ctrl = ProbingController(FAST, num_agents=3, raise_errors=True)
    seen = set()
    for _ in range(8):
        action = ctrl.act(env)
        seen.update(id(v) for v in ctrl.last.agents if v is not None)
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            break
    assert len(seen) >= 3


# --------------------------------------------------------------------------- reference


def test_reference_follows_the_roundabout_ring():
    """On the ring (radius 24 m) the reference lies on the lane centre within 1 cm and
    heads along it within 0.01 rad, and keeps below the curve's speed cap."""
    env = _env("roundabout-v0")
    u = env.unwrapped
    lane_index = ("se", "ex", 1)
    lane = u.road.network.get_lane(lane_index)
    ego = u.vehicle
    ego.position = lane.position(2.0, 0.0)
    ego.heading = lane.heading_at(2.0)
    ego.speed = 12.0  # faster than the ring allows the planner (yaw-rate bound 0.5 rad/s)
    ego.on_state_update()
    assert ego.lane_index == lane_index
    tracker = RouteTracker(u.road.network, ego, "nxs")
    ref, cap = route_reference_candidates(tracker, np.array([*ego.position, ego.heading, ego.speed]), 25, 0.1,
                                          None, (1.0, 0.5, 0.0), 2.0, 5.0, 2.5, 3.0, 0.4)
    assert ref.shape == (3, 26, 4)
    xy, heading = ref[0, :, :2], ref[0, :, 2]
    radius = np.linalg.norm(xy - np.asarray(lane.center), axis=-1)
    on_ring = xy[:, 0] > 0  # the ring from 'se' towards 'nx' (x > 0), before the exit's transition
    assert on_ring.sum() > 10
    np.testing.assert_allclose(radius[on_ring], lane.radius, atol=0.01)
    tangent = np.arctan2(xy[:, 1] - lane.center[1], xy[:, 0] - lane.center[0]) - np.pi / 2  # counter-clockwise in y-down
    err = (heading - tangent + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err[on_ring]).max() < 0.01
    speed = ref[0, :, 3]
    assert speed[-1] < 12.0 and speed.max() <= 12.0 + 1e-9
    assert cap.min() <= 0.4 * lane.radius + 1e-6  # v κ <= 0.4 rad/s on the ring
    assert ref[2, -1, 3] < ref[1, -1, 3] <= ref[0, -1, 3]  # stop < slow <= go (here both at the cap)


def test_route_runs_through_the_roundabout_to_its_exit():
    env = _env("roundabout-v0")
    tracker = RouteTracker(env.unwrapped.road.network, env.unwrapped.vehicle, "nxs")
    tracker.ensure(tracker.sigma + 150.0)
    roads = [lane[:2] for lane in tracker.lanes]
    assert roads[:6] == [("ser", "ses"), ("ses", "se"), ("se", "ex"), ("ex", "ee"), ("ee", "nx"), ("nx", "nxs")]
    xy, heading, _ = tracker.sample(np.linspace(tracker.sigma, tracker.sigma + 140, 141))
    step = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    assert step.max() < 1.2  # no jump where the entry and exit lanes meet the ring off its centre line
    turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    assert turn.max() < 0.15  # no kink (the entry lane ends 1 rad off the ring's heading)


def test_intersection_route_is_the_configured_destination():
    env = _env("intersection-v1")
    ctrl = ProbingController(FAST)
    ctrl.reset(env)
    assert env.unwrapped.config["destination"] == "o1"
    assert [r for r in ctrl.route.roads] == [("o0", "ir0"), ("ir0", "il1"), ("il1", "o1")]


# --------------------------------------------------------------------------- fallbacks


def test_a_raising_planner_gives_a_braking_action():
    env = _env("highway-v0", vehicles_count=3)
    ctrl = ProbingController(FAST)
    ctrl.reset(env)

    def broken(*args, **kwargs):
        raise RuntimeError("solver exploded")

    ctrl.planner.plan = broken
    action = ctrl.act(env)
    assert action[0] < 0 and action[1] == 0.0 and np.all(np.abs(action) <= 1.0)
    assert "solver exploded" in ctrl.last_fallback and ctrl.last.fell_back
    ctrl.planner = type(ctrl.planner)(ctrl.planner_cfg)  # the next step plans again
    env.step(action)
    ctrl.act(env)
    assert ctrl.last_fallback is None


def test_a_non_finite_plan_never_reaches_the_vehicle():
    env = _env("highway-v0", vehicles_count=3)
    ctrl = ProbingController(FAST)
    ctrl.reset(env)
    real = ctrl.planner.plan

    def nan_plan(*args, **kwargs):
        result = real(*args, **kwargs)
        result.controls = torch.full_like(result.controls, math.nan)
        return result

    ctrl.planner.plan = nan_plan
    action = ctrl.act(env)
    assert np.all(np.isfinite(action)) and action[0] < 0
    assert ctrl.last.fell_back and "non-finite" in ctrl.last_fallback
    assert ctrl.last.controls[0] == pytest.approx(-FAST.fallback_decel)


def test_raise_errors_re_raises():
    env = _env("highway-v0", vehicles_count=3)
    ctrl = ProbingController(FAST, raise_errors=True)
    ctrl.reset(env)
    ctrl.planner.plan = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom"))
    with pytest.raises(RuntimeError, match="boom"):
        ctrl.act(env)


def test_policy_callable_and_auto_reset():
    env = make_stock_env("highway-v0", vehicles_count=3)
    ctrl = ProbingController(FAST)
    policy = ctrl.policy(env)
    obs, _ = env.reset(seed=0)
    env.step(policy(obs))
    road = env.unwrapped.road
    obs, _ = env.reset(seed=1)  # a new road: the controller starts a new episode by itself
    policy(obs)
    assert ctrl.route is not None and env.unwrapped.road is not road and ctrl._road is env.unwrapped.road


# --------------------------------------------------------------------------- episodes


def _episode(env_id, seed, steps, planner=None, **options):
    """Run an episode; returns (crashed, progress [m], route lane at the end, fallbacks)."""
    env = _env(env_id, seed=seed)
    ctrl = ProbingController(planner or PlannerConfig(iterations=10), **options)
    fallbacks = 0
    for _ in range(steps):
        action = ctrl.act(env)
        assert action.shape == (2,) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
        fallbacks += int(ctrl.last.fell_back)
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            break
    ctrl.route.update(env.unwrapped.vehicle)
    out = (bool(env.unwrapped.vehicle.crashed), ctrl.route.progress, ctrl.route.lane_index, fallbacks)
    env.close()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_highway_episode(seed):
    """6 s of highway-v0 (50 vehicles): no collision, at least 60 m along the lane
    (10 m/s on average: the traffic drives 20-25 m/s; a stalled ego fails it)."""
    crashed, progress, _, fallbacks = _episode("highway-v0", seed, 60)
    assert not crashed and progress > 60.0 and fallbacks == 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_roundabout_episode(seed):
    """The whole roundabout-v0 episode (11 s): no collision, and the ego leaves the ring
    by its exit (the route lane nx -> nxs, 77 m along the route from the start)."""
    crashed, progress, lane, fallbacks = _episode("roundabout-v0", seed, 110)
    assert not crashed and lane[:2] in (("nx", "nxs"), ("nxs", "nxr")) and progress > 77.0 and fallbacks == 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_intersection_episode(seed):
    """The whole intersection-v1 episode (13 s; a vehicle spawned with probability 0.6
    every step): no collision, and the ego drives the 30-40 m to the box and into its
    left turn (route lane ir0 -> il1, or beyond). Crossing within the 13 s is not
    required: the ego rightly waits at the box while the crossing stream passes
    (measured, seeds 0-2: seed 0 crosses onto il1 -> o1 by 10 s, seeds 1 and 2
    wait inside the box's entry at the time limit)."""
    crashed, progress, lane, fallbacks = _episode("intersection-v1", seed, 130)
    assert not crashed and lane[:2] in (("ir0", "il1"), ("il1", "o1")) and progress > 25.0 and fallbacks == 0
