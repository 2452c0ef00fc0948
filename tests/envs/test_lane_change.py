"""LaneChangeEnv: gymnasium API, determinism, reactions, switch timing, rendering,
observe() shapes and lanes, isolation from highway-env's class-level settings.

States are [x, y, heading, speed]; agents (N, 4), trailing first.
"""
from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest

from torchprobe.config import ConfigError
from torchprobe.envs import LANE_CHANGE_ID, LANE_CHANGE_SCENE_IDS, make_env, register_envs
from torchprobe.envs.lane_change import SCENES, LaneChangeConfig, LaneChangeEnv, lane_change_scene
from torchprobe.envs.observe import HistoryBuffer, observe, stack_observations
from torchprobe.config import DriverConfig
from torchprobe.driver_model import PHI_AGGRESSIVE, PHI_DEFENSIVE

ONE_AGENT = dict(num_agents=1, agent_x=(50.0,), agent_speed=(6.0,))


def steer(env, y_ref: float, lat_speed: float = 1.0, accel: float = 0.0) -> np.ndarray:
    """Action that moves the ego towards lateral position y_ref at about lat_speed [m/s]."""
    u = env.unwrapped
    x, y, h, v = u.vehicle_states()[0]
    vy = np.clip(y_ref - y, -lat_speed, lat_speed)
    heading_ref = np.arcsin(np.clip(vy / max(v, 0.1), -0.9, 0.9))
    return u.action_from_controls(accel, 3.0 * (heading_ref - h))


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs.tobytes(), info["agents"].tobytes(), info["ego"].tobytes()]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out += [obs.tobytes(), info["agents"].tobytes(), info["agent_accel"].tobytes(), bytes([term, trunc])]
        if term or trunc:
            break
    return hashlib.sha256(b"".join(out)).hexdigest()


def random_actions(n, seed=0):
    return np.random.default_rng(seed).uniform(-0.3, 0.3, size=(n, 2)).astype(np.float32)


# --------------------------------------------------------------------------- API


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(LANE_CHANGE_SCENE_IDS["MC"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also makes it with each render mode through the spec
    # gymnasium's checker reports problems as warnings: none may be raised
    assert not caught, [str(w.message) for w in caught]
    env.close()


def test_registration_is_idempotent_and_module_qualified():
    assert register_envs() == []
    for env_id in [LANE_CHANGE_ID, *LANE_CHANGE_SCENE_IDS.values()]:
        assert gym.registry[env_id].entry_point == "torchprobe.envs.lane_change:LaneChangeEnv"
    env = gym.make(LANE_CHANGE_ID)
    assert isinstance(env.unwrapped, LaneChangeEnv)
    env.close()


@pytest.mark.parametrize("alias,name", [("a1", "A.1"), ("A.2", "A.2"), ("lane_change_mc", "MC"), ("b-2", "B.2")])
def test_make_env_names(alias, name):
    env = make_env(alias, seed=3)
    assert env.unwrapped.scene == SCENES[name].replace(seed=3)
    env.close()


def test_config_validation():
    with pytest.raises(ConfigError, match="duration"):
        LaneChangeConfig(duration=1.05)
    with pytest.raises(ConfigError, match="simulation_frequency"):
        LaneChangeConfig(simulation_frequency=15)
    with pytest.raises(ConfigError, match="agent_x"):
        LaneChangeConfig(num_agents=2)
    with pytest.raises(ConfigError, match="unknown"):
        lane_change_scene("A.1", agents=2)
    # a nested mapping is strict too, built from scratch or changing the current value
    with pytest.raises(ConfigError, match=r"driver: unknown field\(s\) \['horizn'\]"):
        LaneChangeConfig.from_dict({"driver": {"horizn": 2.0}})
    with pytest.raises(ConfigError, match=r"switch: unknown field\(s\) \['t'\]"):
        lane_change_scene("B.2", switch={"t": 3})
    with pytest.raises(ConfigError, match=r"switch: missing field\(s\) \['agent', 'phi'\]"):
        lane_change_scene("A.1", switch={"step": 3})  # A.1 has no switch to change
    with pytest.raises(ConfigError, match="driver: expected a DriverConfig"):
        lane_change_scene("A.1", driver=None)
    with pytest.raises(ConfigError, match="randomization: expected a mapping"):
        LaneChangeConfig.from_dict({"randomization": "yes"})
    cfg = lane_change_scene("B.2", switch={"step": 30}, driver={"min_gap": 1.5})
    assert cfg.switch.step == 30 and cfg.switch.agent == 0 and cfg.driver.min_gap == 1.5
    assert cfg.driver.horizon == DriverConfig().horizon
    with pytest.raises(ConfigError, match="scene"):
        LaneChangeEnv(config={"simulation_frequency": 15})
    with pytest.raises(KeyError):
        make_env("C.3")


def test_truncates_on_integer_step_count():
    # 13 s at 10 Hz: a float time comparison would give 131 steps
    env = make_env("A.3", duration=13.0)
    env.reset(seed=0)
    for k in range(1, 200):
        _, _, term, trunc, info = env.step(np.zeros(2, np.float32))
        assert info["step"] == k and info["time"] == pytest.approx(k / 10)
        if term or trunc:
            break
    assert (k, trunc, term) == (130, True, False)
    assert make_env("A.1").unwrapped.scene.duration_steps == 250  # the A scenes last 25 s
    assert make_env("B.1").unwrapped.scene.duration_steps == 150


def test_terminates_on_ego_crash():
    env = make_env("A.3", ego_x=50.0)  # alongside agent 0
    env.reset(seed=0)
    for _ in range(40):
        _, reward, term, trunc, info = env.step(steer(env, 4.0, lat_speed=3.0))
        if term:
            break
    assert term and info["crashed"] and reward == -1.0 and info["agent_crashed"][0]


def test_ego_never_reverses():
    env = make_env("A.3", ego_speed=4.0)
    env.reset(seed=0)
    speeds, xs = [], []
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([-1.0, 0.0], np.float32))
        speeds.append(info["ego"][3])
        xs.append(info["ego"][0])
    assert min(speeds) >= 0.0 and speeds[-1] == 0.0
    assert np.all(np.diff(xs) >= 0.0)


def test_action_from_controls_inverts_the_bicycle():
    env = make_env("A.3")
    env.reset(seed=0)
    omega = 0.2
    _, _, _, _, info = env.step(env.unwrapped.action_from_controls(0.0, omega))
    assert info["ego"][2] == pytest.approx(0.1 * omega, abs=1e-5)
    assert info["ego"][3] == pytest.approx(6.0)


def test_in_target_lane_uses_the_whole_body():
    env = make_env("A.3")
    env.reset(seed=0)
    u = env.unwrapped
    cases = [(4.0, 0.0, True), (3.0, 0.0, True), (2.9, 0.0, False), (4.0, 0.2, True), (3.3, 0.2, False)]
    for y, heading, inside in cases:
        u.vehicle.position[1], u.vehicle.heading = y, heading
        assert u.ego_in_target_lane() is inside, (y, heading)


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_trajectory_in_process():
    acts = random_actions(60)
    env = make_env("MC")
    a = rollout(env, 11, acts)
    assert rollout(env, 11, acts) == a
    assert rollout(make_env("MC"), 11, acts) == a
    assert rollout(env, 12, acts) != a
    # spawns and φ really are drawn from the seed
    i1, i2 = env.reset(seed=11)[1], env.reset(seed=12)[1]
    assert not np.allclose(i1["agents"], i2["agents"]) and not np.allclose(i1["agent_phi"], i2["agent_phi"])


def test_config_seed_makes_unseeded_resets_reproducible():
    def first_two():
        env = make_env("MC", seed=5)
        return [env.reset()[1]["agents"] for _ in range(2)]

    a, b = first_two(), first_two()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], a[1])


def test_same_seed_same_trajectory_in_fresh_subprocess():
    acts = random_actions(60)
    here = rollout(make_env("MC"), 11, acts)
    script = textwrap.dedent(f"""
        import gymnasium as gym, numpy as np, sys
        sys.path.insert(0, {str(__import__('pathlib').Path(__file__).parent)!r})
        import torchprobe.envs  # registers the ids, as a spawned worker would
        from test_lane_change import rollout, random_actions
        from torchprobe.envs.lane_change import LANE_CHANGE_MC
        env = gym.make("torchprobe/LaneChange-MC-v0", config={{"scene": LANE_CHANGE_MC}})
        print(rollout(env, 11, random_actions(60)))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == here


# --------------------------------------------------------------------------- behaviour


def _cut_in(phi):
    """The ego, 5 m ahead (centre to centre) in the next lane, steers in at 1 m/s.

    Returns the agent's speeds up to the moment the ego's body starts to
    overlap the agent's lane (y > 2), where only φ (not the safety rule) acts.
    """
    env = make_env("A.3", ego_x=55.0, agent_phi=(phi,), **ONE_AGENT)
    env.reset(seed=0)
    speeds = []
    for _ in range(60):
        _, _, term, _, info = env.step(steer(env, 4.0))
        if info["ego"][1] > 2.0 or term:
            break
        speeds.append(info["agents"][0, 3])
    return np.array(speeds)


def test_env_defensive_agent_yields_to_cut_in_aggressive_holds_speed():
    v_def, v_agg = _cut_in(PHI_DEFENSIVE), _cut_in(PHI_AGGRESSIVE)
    assert len(v_def) > 10 and len(v_agg) > 10
    np.testing.assert_array_equal(v_agg, 6.0)
    assert v_def.min() < 6.0 - 0.5


@pytest.mark.parametrize("scene", ["A.1", "A.2", "A.3", "B.1", "B.2"])
def test_scene_at_rest_without_the_ego_moving_in(scene):
    env = make_env(scene)
    env.reset(seed=0)
    for _ in range(40):
        _, _, term, _, info = env.step(np.zeros(2, np.float32))
    assert not term
    np.testing.assert_array_equal(info["agent_accel"], 0.0)
    np.testing.assert_allclose(info["agents"][:, 3], 6.0)


@pytest.mark.parametrize("scene,step", [("B.1", 20), ("B.2", 70)])
def test_behaviour_switch_exactly_at_step(scene, step):
    env = make_env(scene)
    _, info = env.reset(seed=0)
    phis = [info["agent_phi"].copy()]
    for _ in range(step + 2):
        _, _, _, _, info = env.step(np.zeros(2, np.float32))
        phis.append(info["agent_phi"].copy())
    for k, phi in enumerate(phis):
        np.testing.assert_allclose(phi[0], PHI_DEFENSIVE if k < step else PHI_AGGRESSIVE)
        np.testing.assert_allclose(phi[1], PHI_AGGRESSIVE)


def test_switch_changes_the_decision_taken_at_that_step():
    # the ego cuts in from t = 0; agent 0 turns aggressive at step 10: identical up
    # to the state at step 10, different decision during step 11 (taken at t = 1.0 s)
    def run(switch):
        env = make_env("B.1", ego_x=55.0, switch=switch)
        env.reset(seed=0)
        infos = []
        for _ in range(12):
            infos.append(env.step(steer(env, 4.0))[4])
        return infos

    base = run(None)
    sw = run({"agent": 0, "step": 10, "phi": PHI_AGGRESSIVE})
    for k in range(10):
        np.testing.assert_array_equal(base[k]["agents"], sw[k]["agents"])
        np.testing.assert_array_equal(base[k]["agent_accel"], sw[k]["agent_accel"])
    assert base[10]["agent_accel"][0] < 0.0  # still yielding
    assert sw[10]["agent_accel"][0] > base[10]["agent_accel"][0]  # aggressive: back up to speed


# --------------------------------------------------------------------------- isolation


def _snapshot_classes():
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.vehicle.kinematics import Vehicle

    from torchprobe.envs.lane_change import EgoVehicle
    from torchprobe.envs.reward_driver import RewardDriver

    return (dict(AbstractEnv.metadata), dict(LaneChangeEnv.metadata), Vehicle.MIN_SPEED, Vehicle.MAX_SPEED,
            dict(vars(RewardDriver)), dict(vars(EgoVehicle)), dict(vars(LaneChangeEnv)))


def test_does_not_depend_on_or_leak_class_settings(monkeypatch):
    from highway_env.vehicle.behavior import IDMVehicle

    before = _snapshot_classes()
    env = make_env("A.1", simulation_frequency=10, render_mode="rgb_array")

    def scripted():
        env.reset(seed=0)
        traj = []
        for _ in range(40):
            traj.append(env.step(steer(env, 4.0))[4]["agents"])
        return np.array(traj)

    a = scripted()
    env.render()
    make_env("A.2", simulation_frequency=20).reset(seed=1)
    assert _snapshot_classes() == before
    # what creating highway-env's intersection env does to the whole process
    monkeypatch.setattr(IDMVehicle, "DISTANCE_WANTED", 7.0)
    monkeypatch.setattr(IDMVehicle, "COMFORT_ACC_MAX", 6.0)
    monkeypatch.setattr(IDMVehicle, "COMFORT_ACC_MIN", -3.0)
    np.testing.assert_array_equal(scripted(), a)


# --------------------------------------------------------------------------- rendering


def test_rgb_array_render_is_not_black():
    env = make_env("A.1", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (200, 800, 3)
    assert frame.mean() > 20 and frame.std() > 10
    # the green ego is drawn
    green = (np.abs(frame.astype(int) - np.array([50, 200, 0])).sum(-1) < 30).sum()
    assert green > 50
    env.close()


# --------------------------------------------------------------------------- observe


def test_observe_shapes_history_and_lanes():
    env = make_env("A.1")
    _, info = env.reset(seed=0)
    buf = HistoryBuffer(num_agents=3, length=5)
    o = observe(env, buf, lane_points=6, lane_spacing=4.0)
    assert o["history"].shape == (1, 3, 5, 4) and o["history_mask"].shape == (1, 3, 5)
    assert o["agent_mask"].shape == (1, 3) and o["ego"].shape == (1, 4) and o["dt"] == pytest.approx(0.1)
    lanes = o["lanes"]
    assert lanes["centerlines"].shape == (1, 3, 3, 6, 2)
    assert lanes["widths"].shape == (1, 3, 3) and lanes["mask"].shape == (1, 3, 3)
    assert o["agent_mask"].all()
    np.testing.assert_array_equal(o["history_mask"][0, :, -1], True)
    np.testing.assert_array_equal(o["history_mask"][0, :, :-1], False)
    np.testing.assert_allclose(o["history"][0, :, -1], info["agents"])
    np.testing.assert_allclose(o["ego"][0], info["ego"])
    # agents in the middle lane: keep y = 4, left y = 0, right y = 8, all present
    np.testing.assert_array_equal(lanes["mask"], True)
    np.testing.assert_allclose(lanes["centerlines"][0, :, :, :, 1], np.array([4.0, 0.0, 8.0])[None, :, None]
                               * np.ones((3, 3, 6)))
    np.testing.assert_allclose(lanes["centerlines"][0, :, 0, :, 0],
                               info["agents"][:, :1] + 4.0 * np.arange(6)[None])
    np.testing.assert_allclose(lanes["widths"], 4.0)
    # a second call in the same step adds nothing; each step adds one entry
    assert observe(env, buf)["history_mask"].sum() == 3
    infos = [info]
    for k in range(6):
        infos.append(env.step(np.zeros(2, np.float32))[4])
        o = observe(env, buf)
        assert o["history_mask"][0].sum(-1).tolist() == [min(k + 2, 5)] * 3
    np.testing.assert_allclose(o["history"][0], np.stack([i["agents"] for i in infos[-5:]], axis=1))
    # a reset starts a new history
    env.reset(seed=1)
    assert observe(env, buf)["history_mask"].sum() == 3


def test_observe_top_lane_has_no_left():
    # agents in the top lane (y = 0), ego below them
    env = make_env("A.3", target_lane=0, ego_lane=1)
    env.reset(seed=0)
    lanes = observe(env, HistoryBuffer(3, 4))["lanes"]
    np.testing.assert_array_equal(lanes["mask"][0], [[True, False, True]] * 3)
    np.testing.assert_allclose(lanes["centerlines"][0, :, 0, :, 1], 0.0)
    np.testing.assert_allclose(lanes["centerlines"][0, :, 2, :, 1], 4.0)
    np.testing.assert_array_equal(lanes["centerlines"][0, :, 1], 0.0)
    # the other convention (left = positive lateral offset): the top lane has no right
    flipped = observe(env, HistoryBuffer(3, 4), left_lane_offset=1)["lanes"]
    np.testing.assert_array_equal(flipped["mask"][0], [[True, True, False]] * 3)
    np.testing.assert_allclose(flipped["centerlines"][0, :, 1, :, 1], 4.0)


def test_stack_observations_pads_agents():
    obs = []
    for scene, n in [("A.1", 3), ("B.1", 2)]:
        env = make_env(scene)
        env.reset(seed=0)
        obs.append(observe(env, HistoryBuffer(n, 4)))
    s = stack_observations(obs)
    assert s["history"].shape == (2, 3, 4, 4) and s["lanes"]["centerlines"].shape[:3] == (2, 3, 3)
    assert s["agent_mask"].tolist() == [[True] * 3, [True, True, False]]
    assert not s["lanes"]["mask"][1, 2].any() and s["ego"].shape == (2, 4)


def test_history_buffer_slots_follow_identity():
    class V:
        def __init__(self, x):
            self.position, self.heading, self.speed = np.array([x, 0.0]), 0.0, 1.0

    a, b, c = V(1.0), V(2.0), V(3.0)
    buf = HistoryBuffer(2, 3)
    buf.record([a, b])
    buf.record([b])  # a leaves: its slot and history are freed
    buf.record([b, c])  # c takes slot 0
    h, m, occ = buf.arrays()
    assert buf.vehicles == [c, b] and occ.all()
    assert m.tolist() == [[False, False, True], [True, True, True]]
    assert h[0, -1, 0] == 3.0 and h[1, :, 0].tolist() == [2.0, 2.0, 2.0]
    buf.record([a, b, c], ego=np.array([3.5, 0.0]))  # more vehicles than slots: the two nearest count
    assert buf.vehicles == [c, b]  # a (farthest) is left out, c and b keep their slots
