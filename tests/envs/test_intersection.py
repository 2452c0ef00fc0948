"""IntersectionEnv: gymnasium API, fixed N with no spawning, removal rows, determinism
(in process and in a fresh subprocess), isolation from highway-env's IDMVehicle
class settings, crossing with a route follower, action inversion, config
validation, rendering, observe(), and the fast paths against highway-env's code.

States are [x, y, heading, speed]; agents (N, 4) in index order.
"""
from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from torchprobe.config import ConfigError
from torchprobe.envs.intersection import (BOX_HALF_SIZE, INTERSECTION_MC, IntersectionConfig, IntersectionEgo,
                                          IntersectionEnv, IntersectionIDMVehicle, IntersectionRoad, LaneLocator,
                                          intersection_scene, route_lane_indices, scene_name)
from torchprobe.envs.observe import HistoryBuffer, observe

N = 7
ENTRY = "torchprobe.envs.intersection:IntersectionEnv"
IDS = {"torchprobe/Intersection-v0": {}, "torchprobe/Intersection-MC-v0": {"config": {"scene": "MC"}}}


def register():
    for env_id, kwargs in IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=ENTRY, kwargs=kwargs)


def follow(env, v_ref: float, lookahead: int = 6, k_heading: float = 2.0, k_speed: float = 1.5) -> np.ndarray:
    """Pure pursuit along route_polyline(1.0) at v_ref, through action_from_controls."""
    u = env.unwrapped
    points = u.route_polyline(1.0)
    x, y, h, v = u.vehicle_states()[0]
    i = int(np.argmin(np.linalg.norm(points - [x, y], axis=1)))
    tx, ty = points[min(i + lookahead, len(points) - 1)]
    err = (np.arctan2(ty - y, tx - x) - h + np.pi) % (2 * np.pi) - np.pi
    return u.action_from_controls(k_speed * (v_ref - v), k_heading * err)


def random_actions(n, seed=0):
    return np.random.default_rng(seed).uniform(-0.3, 0.3, size=(n, 2)).astype(np.float32)


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs.tobytes(), info["agents"].tobytes(), info["ego"].tobytes(), info["agent_exit"].tobytes()]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out += [obs.tobytes(), info["agents"].tobytes(), info["ego"].tobytes(), bytes([term, trunc])]
        if term or trunc:
            break
    return hashlib.sha256(b"".join(out)).hexdigest()


BRAKE = np.array([-1.0, 0.0], np.float32)


# --------------------------------------------------------------------------- API


class _NanFreeInfo(IntersectionEnv):
    """gymnasium's checker compares infos with np.allclose (NaN != NaN); the env's
    NaN entries (agent_phi, removed agents) are by design, so replace them here."""

    def _info(self, obs, action=None):
        return {k: np.nan_to_num(v, nan=-1e9) if isinstance(v, np.ndarray) else v
                for k, v in super()._info(obs, action).items()}


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    register()
    env = gym.make("torchprobe/Intersection-MC-v0")
    assert isinstance(env.unwrapped, IntersectionEnv) and env.unwrapped.scene == INTERSECTION_MC
    assert gym.registry["torchprobe/Intersection-v0"].entry_point == ENTRY
    env.close()
    checked_id = "torchprobe-test/IntersectionNanFreeInfo-v0"
    if checked_id not in gym.registry:
        gym.register(id=checked_id, entry_point=_NanFreeInfo, kwargs={"config": {"scene": "MC"}})
    env = gym.make(checked_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also makes it with each render mode through the spec
    assert not caught, [str(w.message) for w in caught]
    env.close()


def test_scene_names():
    assert scene_name("intersection") == scene_name("fixed") == "fixed"
    assert scene_name("Intersection-MC") == scene_name("mc") == "MC"
    with pytest.raises(KeyError):
        scene_name("A.1")
    assert intersection_scene("MC", seed=3).seed == 3


def test_reset_layout_and_info_shapes():
    env = IntersectionEnv()
    obs, info = env.reset(seed=0)
    assert obs.shape == (N + 1, 5) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[:, 0], 1.0)
    assert info["step"] == 0 and info["time"] == 0.0
    assert info["ego"].shape == (4,) and info["agents"].shape == (N, 4)
    for key, dtype in (("agent_present", bool), ("agent_defensive", bool), ("agent_crashed", bool),
                       ("agent_yielding", bool), ("agent_exit", np.integer)):
        assert info[key].shape == (N,) and np.issubdtype(info[key].dtype, dtype), key
    assert info["agent_phi"].shape == (N, 3) and np.isnan(info["agent_phi"]).all()
    assert info["agent_present"].all() and not info["agent_defensive"].any()
    assert not (info["crashed"] or info["offroad"] or info["crossed"] or info["in_intersection"])
    # the ego on the south approach at s = 60, driving up (-y)
    lane = env.road.network.get_lane(("o0", "ir0", 0))
    np.testing.assert_allclose(info["ego"], [*lane.position(60.0, 0.0), -np.pi / 2, 7.0])
    assert len(env.road.vehicles) == N + 1 and env.road.vehicles[-1] is env.vehicle
    assert len(env.agents) == N and all(isinstance(a, IntersectionIDMVehicle) for a in env.agents)
    assert env.route == route_lane_indices("south", "straight") and env.route_speed == 8.5
    # agents' routes end at their exits; nobody starts inside the box
    for a, e in zip(env.all_agents, info["agent_exit"]):
        assert a.route[-1][:2] == (f"il{e}", f"o{e}")
    assert (np.abs(info["agents"][:, :2]).max(axis=1) > BOX_HALF_SIZE).all()


def test_no_spawning_never_more_than_n_and_removed_rows_are_nan():
    env = IntersectionEnv()
    env.reset(seed=0)
    initial = {id(v) for v in env.road.vehicles}
    for _ in range(100):
        _, _, _, _, info = env.step(BRAKE)
        assert len(env.road.vehicles) <= N + 1 and {id(v) for v in env.road.vehicles} <= initial
        assert info["agents"].shape == (N, 4)
    assert info["agent_present"].all() and not info["crashed"]
    # agent 0 (west, straight) teleported near the end of its exit lane: removed after the next step
    a0 = env.all_agents[0]
    exit_index = route_lane_indices("west", "straight")[2]
    lane = env.road.network.get_lane(exit_index)
    a0.position, a0.heading = lane.position(79.5, 0.0), lane.heading_at(79.5)
    a0.on_state_update()
    a0.target_lane_index, a0.route = exit_index, [exit_index]
    obs, _, _, _, info = env.step(BRAKE)
    assert a0 not in env.road.vehicles and len(env.road.vehicles) == N
    assert info["agent_present"].tolist() == [False] + [True] * (N - 1)
    assert np.isnan(info["agents"][0]).all() and np.isfinite(info["agents"][1:]).all()
    assert not info["agent_crashed"][0] and obs[1].tolist() == [0.0] * 5
    assert len(env.agents) == N - 1 and env.agents[0] is env.all_agents[1]
    for _ in range(5):
        _, _, _, _, info = env.step(BRAKE)
        assert len(env.road.vehicles) == N and not info["agent_present"][0]


def test_truncates_on_integer_step_count():
    env = IntersectionEnv(config={"scene": {"duration": 1.3}})
    env.reset(seed=0)
    for k in range(1, 50):
        _, _, term, trunc, info = env.step(BRAKE)
        assert info["step"] == k and info["time"] == pytest.approx(k / 10)
        if term or trunc:
            break
    assert (k, trunc, term) == (13, True, False)
    assert IntersectionConfig().duration_steps == 300


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_trajectory_in_process():
    acts = random_actions(40)
    env = IntersectionEnv(config="MC")
    a = rollout(env, 11, acts)
    assert rollout(env, 11, acts) == a
    assert rollout(IntersectionEnv(config="MC"), 11, acts) == a
    assert rollout(env, 12, acts) != a
    # spawns, speeds and routes are drawn from the seed, inside the approach lanes
    draws = [env.reset(seed=s)[1] for s in range(6)]
    assert len({d["agents"].tobytes() for d in draws}) == 6
    assert len({d["agent_exit"].tobytes() for d in draws}) > 1
    for d in draws:
        assert (np.abs(d["agents"][:, :2]).max(axis=1) > BOX_HALF_SIZE).all()
    # the fixed scene does not depend on the seed
    fixed = IntersectionEnv()
    np.testing.assert_array_equal(fixed.reset(seed=1)[1]["agents"], fixed.reset(seed=2)[1]["agents"])


def test_config_seed_makes_unseeded_resets_reproducible():
    def first_two():
        env = IntersectionEnv(config=intersection_scene("MC", seed=5))
        return [env.reset()[1]["agents"] for _ in range(2)]

    a, b = first_two(), first_two()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], a[1])


def test_same_seed_same_trajectory_in_fresh_subprocess():
    acts = random_actions(40)
    here = rollout(IntersectionEnv(config="MC"), 11, acts)
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_intersection import rollout, random_actions, register
        import gymnasium as gym
        register()  # as a spawned worker would, through the module-qualified entry point
        env = gym.make("torchprobe/Intersection-MC-v0")
        print(rollout(env.unwrapped, 11, random_actions(40)))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == here


# --------------------------------------------------------------------------- isolation


def _idm_attrs():
    from highway_env.vehicle.behavior import IDMVehicle

    return {k: IDMVehicle.__dict__.get(k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN",
                                                    "TIME_WANTED", "DELTA", "ACC_MAX")}


def _lane_change_states():
    from torchprobe.envs import make_env

    env = make_env("A.1")
    env.reset(seed=0)
    states = [env.unwrapped.vehicle_states()]
    for _ in range(30):
        env.step(np.zeros(2, np.float32))
        states.append(env.unwrapped.vehicle_states())
    env.close()
    return np.array(states)


def test_does_not_leak_idm_class_attributes_into_the_process():
    before = _idm_attrs()
    lane_change_before = _lane_change_states()
    for cfg in ("fixed", "MC"):
        env = IntersectionEnv(config=cfg, render_mode="rgb_array")
        env.reset(seed=3)
        for _ in range(20):
            env.step(np.zeros(2, np.float32))
        env.render()
        env.close()
    assert _idm_attrs() == before
    np.testing.assert_array_equal(_lane_change_states(), lane_change_before)


def test_preserve_idm_class_attributes_restores_them():
    from highway_env.vehicle.behavior import IDMVehicle

    from torchprobe.envs.intersection import preserve_idm_class_attributes

    before = _idm_attrs()
    with pytest.raises(RuntimeError):
        with preserve_idm_class_attributes():
            IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN = 7, 6, -3
            raise RuntimeError
    assert _idm_attrs() == before


def test_does_not_depend_on_idm_class_attributes(monkeypatch):
    from highway_env.vehicle.behavior import IDMVehicle

    acts = random_actions(40, seed=1)
    a = rollout(IntersectionEnv(config="MC"), 4, acts)
    # what creating highway-env's own intersection env does to the process, and worse
    for name, value in (("DISTANCE_WANTED", 7.0), ("COMFORT_ACC_MAX", 6.0), ("COMFORT_ACC_MIN", -3.0),
                        ("TIME_WANTED", 0.5), ("DELTA", 2.0)):
        monkeypatch.setattr(IDMVehicle, name, value)
    assert rollout(IntersectionEnv(config="MC"), 4, acts) == a


# --------------------------------------------------------------------------- driving


@pytest.mark.parametrize("turn", ["straight", "left", "right"])
def test_route_polyline_is_continuous_from_start_to_exit(turn):
    env = IntersectionEnv(config=intersection_scene("fixed", ego_turn=turn))
    _, info = env.reset(seed=0)
    for spacing in (1.0, 2.5):
        pts = env.route_polyline(spacing)
        steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert pts.ndim == 2 and pts.shape[1] == 2 and len(pts) > 100 / spacing
        assert steps.max() <= 1.5 * spacing and steps.min() > 0
        np.testing.assert_allclose(pts[0], info["ego"][:2], atol=1e-9)
        exit_lane = env.road.network.get_lane(env.route[2])
        np.testing.assert_allclose(pts[-1], exit_lane.position(exit_lane.length, 0.0), atol=1e-9)
    with pytest.raises(ValueError):
        env.route_polyline(0.0)


@pytest.mark.parametrize("turn", ["straight", "left", "right"])
def test_route_follower_crosses_the_fixed_scene(turn):
    env = IntersectionEnv(config=intersection_scene("fixed", ego_turn=turn))
    env.reset(seed=0)
    inside = False
    for _ in range(env.scene.duration_steps):
        _, reward, term, trunc, info = env.step(follow(env, 6.0))
        inside |= info["in_intersection"]
        if term or trunc:
            break
    assert term and info["crossed"] and not info["crashed"] and reward == 1.0
    assert inside and not info["in_intersection"] and not info["offroad"]
    exit_lane = env.road.network.get_lane(env.route[2])
    s, lat = exit_lane.local_coordinates(info["ego"][:2])
    assert s >= env.scene.exit_distance and abs(lat) < 1.0


def test_terminates_on_ego_crash():
    # at 8.5 m/s straight through, the ego meets agent 0 (west, straight, priority)
    env = IntersectionEnv()
    env.reset(seed=0)
    for _ in range(200):
        _, reward, term, trunc, info = env.step(follow(env, 8.5))
        if term or trunc:
            break
    assert term and info["crashed"] and reward == -1.0 and info["agent_crashed"].any()


def test_action_from_controls_inverts_the_bicycle():
    env = IntersectionEnv()
    env.reset(seed=0)
    omega = 0.2
    h0 = env.vehicle.heading
    _, _, _, _, info = env.step(env.action_from_controls(0.0, omega))
    assert info["ego"][2] == pytest.approx(h0 + 0.1 * omega, abs=1e-5)
    assert info["ego"][3] == pytest.approx(7.0)
    _, _, _, _, info = env.step(env.action_from_controls(2.0, 0.0))
    assert info["ego"][3] == pytest.approx(7.2)
    np.testing.assert_allclose(env.action_from_controls(-5.0, 0.0), [-1.0, 0.0])
    np.testing.assert_allclose(env.action_from_controls(99.0, 99.0), [1.0, 1.0])
    # full braking stops the ego without reversing
    for _ in range(30):
        _, _, _, _, info = env.step(BRAKE)
        assert info["ego"][3] >= 0.0
    assert info["ego"][3] == 0.0
    np.testing.assert_allclose(env.action_from_controls(0.0, 0.5), [0.0, 0.0])


def test_config_validation():
    cases = [
        (dict(duration=1.05), "duration"),
        (dict(simulation_frequency=15), "simulation_frequency"),
        (dict(regulation_frequency=3), "regulation_frequency"),
        (dict(regulation="polite"), "regulation"),
        (dict(num_agents=6), "agent_s"),
        (dict(agent_approach=("west",) * 6 + ("up",)), "agent_approach"),
        (dict(agent_turn=("straight",) * 6 + ("u-turn",)), "agent_turn"),
        (dict(ego_turn="back"), "ego_turn"),
        (dict(ego_s=120.0), "ego_s"),
        (dict(ego_s="far"), "ego_s"),
        (dict(ego_s=80.0), "agent_s\\[6\\]"),  # 2 m behind agent 6 on the south approach
        (dict(ego_speed=50.0), "ego_speed"),
        (dict(exit_distance=90.0), "exit_distance"),
        (dict(ego_steering_range=(0.5, -0.5)), "ego_steering_range"),
        (dict(randomization=True), "randomization"),
    ]
    for kwargs, field in cases:
        with pytest.raises(ConfigError, match=field):
            IntersectionConfig(**kwargs)
    with pytest.raises(ConfigError, match="turn_probabilities"):
        intersection_scene("MC", randomization={"turn_probabilities": (0.5, 0.5, 0.5)})
    with pytest.raises(ConfigError, match="position_jitter"):
        intersection_scene("MC", randomization={"position_jitter": -1.0})
    with pytest.raises(ConfigError, match="agent_s"):
        intersection_scene("MC", randomization={"position_jitter": 20.0})  # same-approach spawns could overlap
    with pytest.raises(ConfigError, match="unknown"):
        IntersectionConfig.from_dict({"agents": 7})
    with pytest.raises(ConfigError, match="unknown"):
        intersection_scene("MC", randomization={"jitter": 1.0})
    with pytest.raises(ConfigError, match="scene"):
        IntersectionEnv(config={"simulation_frequency": 15})
    cfg = intersection_scene("MC", randomization={"speed_jitter": 0.5})
    assert cfg.randomization.speed_jitter == 0.5 and cfg.randomization.position_jitter == 5.0


# --------------------------------------------------------------------------- rendering, observe


def test_rgb_array_render_is_not_black():
    env = IntersectionEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (600, 600, 3)
    assert frame.std() > 5
    green = (np.abs(frame.astype(int) - np.array([50, 200, 0])).sum(-1) < 30).sum()
    assert green > 50  # the ego is drawn
    env.close()


def test_observe_gives_seven_slots_with_finite_lanes():
    env = IntersectionEnv()
    _, info = env.reset(seed=0)
    buf = HistoryBuffer(N, 10)
    o = observe(env, buf)
    assert o["history"].shape == (1, N, 10, 4) and o["agent_mask"].shape == (1, N)
    assert o["agent_mask"].all() and o["dt"] == pytest.approx(0.1)
    np.testing.assert_allclose(o["history"][0, :, -1], info["agents"])  # slot i is agent i
    np.testing.assert_allclose(o["ego"][0], info["ego"])
    lanes = o["lanes"]
    assert np.isfinite(lanes["centerlines"]).all() and lanes["mask"][0, :, 0].all()
    np.testing.assert_allclose(lanes["widths"][0, :, 0], 4.0)
    for _ in range(12):
        _, _, _, _, info = env.step(BRAKE)
        o = observe(env, buf)
    assert o["history_mask"][0].all()
    np.testing.assert_allclose(o["history"][0, :, -1], info["agents"])
    present = o["agent_mask"][0]
    assert np.isfinite(o["lanes"]["centerlines"][0, present]).all()


# --------------------------------------------------------------------------- fast paths


def test_lane_locator_and_ego_prediction_match_highway_env():
    from highway_env.vehicle.kinematics import Vehicle

    env = IntersectionEnv()
    env.reset(seed=0)
    net = env.road.network
    locator = LaneLocator(net)
    rng = np.random.default_rng(0)
    for p, h in zip(rng.uniform(-40, 40, (400, 2)), rng.uniform(-4, 4, 400)):
        assert locator.closest(p, h) == net.get_closest_lane_index(p, h)
    for p, h in zip(env.route_polyline(0.5), rng.uniform(-4, 4, 10_000)):  # on the lanes, ties included
        assert locator.closest(p, h) == net.get_closest_lane_index(p, h)
    ego = env.vehicle
    times = np.arange(0.25, 3.0, 0.25)
    for steering, crashed in ((0.0, False), (0.3, False), (-0.2, True)):
        ego.action = {"steering": steering, "acceleration": 1.0}
        ego.crashed = crashed
        fast = ego.predict_trajectory_constant_speed(times)
        stock = Vehicle.predict_trajectory_constant_speed(ego, times)  # deep-copies the ego
        np.testing.assert_array_equal(np.array(fast[0]), np.array(stock[0]))
        np.testing.assert_array_equal(np.array(fast[1]), np.array(stock[1]))
    assert isinstance(ego, IntersectionEgo)


def test_fast_paths_give_highway_envs_trajectories(monkeypatch):
    from highway_env.road.regulation import RegulatedRoad
    from highway_env.vehicle.kinematics import Vehicle

    acts = [None] * 40

    def run():
        env = IntersectionEnv(config="MC")
        env.reset(seed=2)
        out = []
        for _ in acts:
            out.append(env.step(follow(env, 6.0))[4]["agents"])
        return np.array(out)

    fast = run()
    monkeypatch.setattr(IntersectionIDMVehicle, "on_state_update", Vehicle.on_state_update)
    monkeypatch.setattr(IntersectionEgo, "on_state_update", Vehicle.on_state_update)
    monkeypatch.setattr(IntersectionEgo, "predict_trajectory_constant_speed",
                        Vehicle.predict_trajectory_constant_speed)
    np.testing.assert_array_equal(run(), fast)
    # and "highway-env" regulation is highway-env's conflict check and priority rule
    env = IntersectionEnv(config=intersection_scene("fixed", regulation="highway-env", regulation_frequency=2,
                                                    conflict_horizon=3.0))
    env.reset(seed=0)
    road = env.road
    assert isinstance(road, IntersectionRoad)
    checked = conflicts = 0
    for k in range(40):
        env.step(np.zeros(2, np.float32))
        if k < 20:
            continue
        road._predictions = {}
        vs = road.vehicles
        for i in range(len(vs)):
            for j in range(i + 1, len(vs)):
                assert road.is_conflict_possible(vs[i], vs[j]) is bool(RegulatedRoad.is_conflict_possible(vs[i], vs[j]))
                assert road.respect_priorities(vs[i], vs[j]) is RegulatedRoad.respect_priorities(vs[i], vs[j])
                checked += 1
                conflicts += road.is_conflict_possible(vs[i], vs[j])
    assert checked == 20 * 28 and conflicts > 0


def test_observed_keep_lane_follows_the_route_through_the_turn():
    """A turning vehicle's 'keep' candidate runs along its route (through the turn),
    not straight on past the end of its approach lane."""
    from torchprobe.envs import make_env
    from torchprobe.envs.observe import HistoryBuffer, observe

    env = make_env("intersection")
    env.reset(seed=0)
    u = env.unwrapped
    obs = observe(u, HistoryBuffer(7, 3), lane_points=12, lane_spacing=4.0)
    cl = obs["lanes"]["centerlines"][0, :, 0]
    turned = 0
    for i in range(len(u.all_agents)):
        if not obs["agent_mask"][0, i]:
            continue
        steps = np.linalg.norm(np.diff(cl[i], axis=0), axis=1)
        assert np.allclose(steps, 4.0, atol=0.1)  # continuous, evenly spaced along the route
        d0, d1 = cl[i][1] - cl[i][0], cl[i][-1] - cl[i][-2]
        cosang = float(d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1))
        if cosang < 0.5:  # direction changed by more than 60 degrees over 44 m
            turned += 1
    assert turned >= 1  # the fixed scene has left and right turners within reach
    env.close()


def test_agents_stop_instead_of_reversing():
    # highway-env's IDM brakes through zero speed into reverse; the scene's drivers stop
    env = IntersectionEnv(config="MC")
    env.reset(seed=0)
    car = env.agents[0]
    car.speed = 0.2
    car.action = {"steering": 0.0, "acceleration": -6.0}
    x0 = car.position.copy()
    car.step(0.05)
    assert car.speed == 0.0
    np.testing.assert_allclose(np.linalg.norm(car.position - x0), 0.2 * 0.05, rtol=1e-9)  # this step at 0.2 m/s
    car.action = {"steering": 0.0, "acceleration": -6.0}
    car.step(0.05)
    assert car.speed == 0.0
    car.action = {"steering": 0.0, "acceleration": 2.0}  # and drives off again
    car.step(0.05)
    assert car.speed == pytest.approx(0.1)
