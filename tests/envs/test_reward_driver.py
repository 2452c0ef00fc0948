"""RewardDriver: features against a loop reference, reactions to a cut-in, safety.

Agent-frame states are [s, l, v] (N, 3); others [s, l, v_s, v_l] (N, J, 4).
The agent drives in its lane at l = 0; the ego's lane centre is at l = -4.
"""
from __future__ import annotations

import numpy as np
import pytest

from torchprobe.config import DriverConfig
from torchprobe.driver_model import PHI_AGGRESSIVE, PHI_DEFENSIVE, candidate_motion, choose_acceleration, driver_features
from torchprobe.envs.reward_driver import RewardDriver

CFG = DriverConfig()
V_BAR = 6.0


def ref_features(state, others, mask, cfg, v_bar):
    """Loop reference written from the math: fine numerical integration of the speed."""
    s0, l0, v0 = state
    taus = cfg.dt * np.arange(1, cfg.steps + 1)
    out = []
    for a in cfg.candidates:
        f = np.zeros(3)
        for tau in taus:
            grid = np.linspace(0.0, tau, 2001)
            vel = np.clip(v0 + a * grid, 0.0, cfg.max_speed)
            s = s0 + np.trapezoid(vel, grid)
            v = vel[-1]
            f[0] -= abs(v - v_bar)
            f[2] -= np.hypot(s - (s0 + v_bar * tau), l0)
            for (sj, lj, vsj, vlj), m in zip(others, mask):
                if not m:
                    continue
                dl0 = lj - l0
                side = 1.0 if dl0 >= 0 else -1.0
                dl = max(side * (dl0 + vlj * tau), 0.0)
                d = abs(sj + vsj * tau - s) + cfg.lateral_weight * max(dl - cfg.vehicle_width, 0.0)
                weight = 1.0 if sj >= s0 else cfg.rear_weight  # ahead or behind at the start
                f[1] += weight * cfg.distance_cap * np.tanh(d / cfg.distance_cap)
        out.append(f)
    return np.array(out)


def pick(phi, ego, others=(), cfg=CFG, v0=V_BAR):
    rows = [ego, *others]
    o = np.array([rows], dtype=float)
    m = np.ones(o.shape[:2], dtype=bool)
    return float(choose_acceleration(np.array([[0.0, 0.0, v0]]), o, m, np.array([phi]), np.array([V_BAR]), cfg)[0])


@pytest.mark.parametrize("rear_weight", [0.0, 0.3, 1.0])
def test_features_match_loop_reference(rng, rear_weight):
    cfg = DriverConfig(rear_weight=rear_weight)
    N, J = 3, 4
    state = np.column_stack([rng.uniform(-5, 5, N), rng.uniform(-0.3, 0.3, N), rng.uniform(0, 10, N)])
    others = np.stack([rng.uniform(-20, 20, (N, J)), rng.uniform(-6, 6, (N, J)),
                       rng.uniform(0, 10, (N, J)), rng.uniform(-1.5, 1.5, (N, J))], axis=-1)
    mask = rng.uniform(size=(N, J)) < 0.8
    feats, _ = driver_features(state, others, mask, cfg, np.full(N, V_BAR))
    for n in range(N):
        np.testing.assert_allclose(feats[n], ref_features(state[n], others[n], mask[n], cfg, V_BAR), atol=2e-3)


def test_batched_equals_one_at_a_time(rng):
    N, J = 4, 3
    state = np.column_stack([rng.uniform(-5, 5, N), np.zeros(N), rng.uniform(3, 8, N)])
    others = np.stack([rng.uniform(-15, 15, (N, J)), rng.choice([-4.0, -2.5, 0.0], (N, J)),
                       rng.uniform(3, 8, (N, J)), rng.uniform(0, 1, (N, J))], axis=-1)
    mask = np.ones((N, J), dtype=bool)
    phi = np.array([PHI_DEFENSIVE, PHI_AGGRESSIVE] * 2)
    together = choose_acceleration(state, others, mask, phi, np.full(N, V_BAR), CFG)
    alone = [choose_acceleration(state[n:n + 1], others[n:n + 1], mask[n:n + 1], phi[n:n + 1],
                                 np.array([V_BAR]), CFG)[0] for n in range(N)]
    np.testing.assert_array_equal(together, alone)


@pytest.mark.parametrize("phi", [PHI_AGGRESSIVE, PHI_DEFENSIVE])
def test_free_road_holds_desired_speed(phi):
    far_ego = [200.0, -4.0, V_BAR, 0.0]
    assert pick(phi, far_ego) == 0.0
    # the scene's own spacing (14 m, leader and follower) leaves both at rest
    assert pick(phi, far_ego, [[14.0, 0.0, V_BAR, 0.0], [-14.0, 0.0, V_BAR, 0.0]]) == 0.0
    # below v̄ with nobody near: speeds up
    assert pick(phi, far_ego, v0=3.0) > 0.0


@pytest.mark.parametrize("ds", [3.0, 5.0, 7.0])
def test_defensive_yields_to_cut_in_aggressive_does_not(ds):
    # ego alongside just ahead, its centre 2.5 m from the agent's, moving in at 1 m/s
    ego = [ds, -2.5, V_BAR, 1.0]
    a_def, a_agg = pick(PHI_DEFENSIVE, ego), pick(PHI_AGGRESSIVE, ego)
    assert a_agg == 0.0
    assert a_def <= -0.5
    assert a_def < a_agg


def test_defensive_yields_to_cut_in_with_a_follower():
    # scene A.2's middle agent: an aggressive follower 14 m back, a car nosing in
    # 6.5 m ahead. Counting the follower like the car ahead (rear_weight 1), the
    # two pulls cancel and it holds its speed (measured before rear_weight
    # existed); a driver minding what is ahead of it yields.
    ego = [6.5, -2.5, V_BAR, 1.0]
    follower = [-14.0, 0.0, V_BAR, 0.0]
    assert pick(PHI_DEFENSIVE, ego, [follower], cfg=DriverConfig(rear_weight=1.0)) == 0.0
    assert pick(PHI_DEFENSIVE, ego, [follower]) <= -0.5
    assert pick(PHI_AGGRESSIVE, ego, [follower]) == 0.0


def test_defensive_ignores_a_car_that_stays_in_its_lane():
    for ds in (3.0, 6.0, 9.0):
        assert pick(PHI_DEFENSIVE, [ds, -4.0, V_BAR, 0.0]) == 0.0


def test_stronger_cut_in_stronger_yield():
    slow = pick(PHI_DEFENSIVE, [4.0, -3.0, V_BAR, 0.3])
    fast = pick(PHI_DEFENSIVE, [4.0, -3.0, V_BAR, 1.5])
    assert fast <= slow < 0.0


def test_never_plans_into_a_leader():
    # a slower car 6 m ahead (bumper gap 1 m... closer than min_gap) in the lane: aggressive must brake
    cfg = CFG
    state = np.array([[0.0, 0.0, 8.0]])
    others = np.array([[[10.0, 0.0, 4.0, 0.0]]])
    mask = np.ones((1, 1), dtype=bool)
    a = choose_acceleration(state, others, mask, np.array([PHI_AGGRESSIVE]), np.array([8.0]), cfg)
    _, margin = driver_features(state, others, mask, cfg, np.array([8.0]))
    chosen = list(cfg.candidates).index(a[0])
    assert a[0] < 0.0 and margin[0, chosen] >= 0.0
    # a car that has only nosed in (no lateral overlap yet) is not a leader
    others_side = np.array([[[7.0, -3.0, 8.0, 0.5]]])
    assert choose_acceleration(state, others_side, mask, np.array([PHI_AGGRESSIVE]), np.array([8.0]), cfg)[0] == 0.0


def test_speed_never_negative_in_candidate_model():
    tau = 0.1 * np.arange(1, 31)
    s, v = candidate_motion(np.array([0.0]), np.array([2.0]), np.array([-5.0, 0.0, 3.0]), tau, 40.0)
    assert np.all(v >= 0.0)
    # braking at 5 m/s² from 2 m/s stops after 0.4 m and stays there
    np.testing.assert_allclose(s[0, 0, 5:], 0.4, atol=1e-12)
    np.testing.assert_allclose(s[0, 1], 2.0 * tau)
    np.testing.assert_allclose(s[0, 2], 2.0 * tau + 1.5 * tau ** 2)


def test_config_validation():
    with pytest.raises(ValueError):
        DriverConfig(horizon=1.05)
    with pytest.raises(ValueError):
        DriverConfig(candidates=(-1.0, 1.0))  # no 0
    with pytest.raises(ValueError):
        DriverConfig(candidates=(1.0, 0.0, -1.0))  # not ascending
    with pytest.raises(ValueError, match="rear_weight"):
        DriverConfig(rear_weight=1.5)


def test_no_class_level_state():
    from highway_env.road.road import Road, RoadNetwork
    before = dict(vars(RewardDriver))
    road = Road(RoadNetwork.straight_road_network(3, length=500))
    a = RewardDriver(road, [10.0, 4.0], 0.0, 6.0, phi=PHI_DEFENSIVE, v_bar=5.0,
                     config=DriverConfig(horizon=2.0), decision_period=2)
    b = RewardDriver(road, [30.0, 4.0], 0.0, 6.0, phi=PHI_AGGRESSIVE, v_bar=7.0)
    a.phi = PHI_AGGRESSIVE
    assert dict(vars(RewardDriver)) == before
    assert a.config.horizon == 2.0 and b.config.horizon == CFG.horizon
    assert a.v_bar == 5.0 and b.v_bar == 7.0 and a.decision_period == 2 and b.decision_period == 1
