"""Episode metrics on hand-made trajectories, every number worked out by hand."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from torchprobe.runner.metrics import EpisodeResult, episode_metrics, jerk_metrics, merge_gaps

DT = 0.1


def ego_track(speeds, headings, y=0.0):
    """(S+1, 4) ego states with the given speeds and headings (x from the speeds)."""
    v = np.asarray(speeds, float)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    return np.stack([x, np.full_like(v, y), np.asarray(headings, float), v], -1)


def test_jerk_by_hand():
    # a = Δv/dt = [1, 2, 0, -3] -> jerk = [10, -20, -30] -> mean |j| = 20
    # ω = Δθ/dt = [0.1, 0.2, 0, -0.1] -> Δω/dt = [1, -2, -1] -> mean 4/3
    ego = ego_track([6.0, 6.1, 6.3, 6.3, 6.0], [0.0, 0.01, 0.03, 0.03, 0.02])
    jerk, ang = jerk_metrics(ego, DT)
    assert jerk == pytest.approx(20.0)
    assert ang == pytest.approx(4.0 / 3.0)
    # commanded controls instead: a = [0, 1, 3] -> [10, 20] -> 15; ω = [0, 0, 0.2] -> [0, 2] -> 1
    jerk_c, ang_c = jerk_metrics(ego, DT, controls=np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.2]]))
    assert (jerk_c, ang_c) == (pytest.approx(15.0), pytest.approx(1.0))


def test_yaw_rate_wraps_across_pi():
    # heading π - 0.01 -> -π + 0.01 -> -π + 0.03: ω = [0.2, 0.2], no 2π jump
    ego = ego_track([5.0, 5.0, 5.0], [math.pi - 0.01, -math.pi + 0.01, -math.pi + 0.03])
    assert jerk_metrics(ego, DT)[1] == pytest.approx(0.0, abs=1e-9)


def test_merge_gaps_by_hand():
    ego = np.array([60.0, 4.0, 0.0, 6.0])
    agents = np.array([[50.0, 4.2, 0, 6], [68.0, 3.9, 0, 6], [80.0, 4.0, 0, 6], [61.0, 0.0, 0, 6], [62.0, 4.0, 0, 6]])
    mask = np.array([True, True, True, True, False])  # agent 3 is in another lane, agent 4 is padding
    gap_a, gap_b, ia, ib = merge_gaps(ego, agents, mask, target_lane_y=4.0, lane_width=4.0, vehicle_length=5.0)
    assert (gap_a, gap_b, ia, ib) == (pytest.approx(68 - 60 - 5), pytest.approx(60 - 50 - 5), 1, 0)
    # nobody behind
    gap_a, gap_b, ia, ib = merge_gaps(np.array([45.0, 4.0, 0, 6]), agents, mask, 4.0, 4.0, 5.0)
    assert ia == 0 and gap_a == pytest.approx(0.0) and ib == -1 and math.isnan(gap_b)


def scene(in_lane, crashed=None):
    S1 = len(in_lane)
    ego = ego_track([6.0] * S1, [0.0] * S1)
    ego[:, 1] = np.linspace(0.0, 4.0, S1)
    agents = np.zeros((S1, 2, 4))
    agents[:, 0, 0] = ego[:, 0] - 8.0  # 8 m behind: gap 3 m
    agents[:, 1, 0] = ego[:, 0] + 12.0  # 12 m ahead: gap 7 m
    agents[:, :, 1] = 4.0
    agents[2, 1, 0] = ego[2, 0] + 3.0  # closest approach: centre distance sqrt(9 + (4 - y)^2) at step 2
    crashed = np.zeros(S1, bool) if crashed is None else np.asarray(crashed)
    return ego, agents, np.array(in_lane), crashed


def test_time_to_merge_success_and_min_distance():
    ego, agents, in_lane, crashed = scene([False, False, False, True, True])
    m = episode_metrics(ego, agents, np.array([True, True]), in_lane, crashed, DT, target_lane_y=4.0)
    assert m["success"] and not m["collision"]
    assert m["merge_step"] == 3 and m["time_to_merge"] == pytest.approx(0.3)
    assert m["gap_behind"] == pytest.approx(3.0) and m["gap_ahead"] == pytest.approx(7.0)
    assert m["merged_ahead_of"] == 0 and m["merged_behind"] == 1
    assert m["mean_speed"] == pytest.approx(6.0) and m["mean_jerk"] == pytest.approx(0.0)
    assert m["min_distance"] == pytest.approx(math.hypot(3.0, 4.0 - ego[2, 1]))


def test_collision_is_no_success_and_never_merging_gives_nan():
    ego, agents, in_lane, _ = scene([False, False, True, True, True])
    m = episode_metrics(ego, agents, np.array([True, True]), in_lane, np.array([0, 0, 0, 0, 1], bool), DT, 4.0)
    assert m["collision"] and not m["success"] and m["time_to_merge"] == pytest.approx(0.2)
    ego, agents, in_lane, crashed = scene([False] * 5)
    m = episode_metrics(ego, agents, np.array([True, True]), in_lane, crashed, DT, 4.0)
    assert not m["success"] and math.isnan(m["time_to_merge"]) and m["merged_ahead_of"] == -1
    # padding agents never count towards the distance
    m = episode_metrics(ego, agents, np.array([True, False]), in_lane, crashed, DT, 4.0)
    assert m["min_distance"] == pytest.approx(8.0)


def test_episode_result_to_dict_is_json():
    r = EpisodeResult(
        scene="A.1", seed=0, planner="probing", predictor="glk", steps=2, duration=0.2, terminated=False,
        truncated=True, success=False, collision=False, time_to_merge=math.nan, merge_step=-1, gap_ahead=math.nan,
        gap_behind=math.nan, merged_ahead_of=-1, merged_behind=-1, mean_speed=np.float64(6.0), mean_jerk=0.0,
        mean_angular_jerk=0.0, min_distance=7.0, fallbacks=0, constraint_violation=0.0, planner_ms=1.0, wall_s=1.0,
        agent_phi=np.ones((3, 3)), agent_defensive=np.array([True, False, False]), phi_mean=np.zeros((3, 3, 3)),
        phi2_ranking=[0, 1, 2], candidate=np.array([1, 1]), trajectory={"ego": np.zeros((3, 4))})
    assert "trajectory" not in r.to_dict()
    d = r.to_dict(trajectory=True)
    back = json.loads(json.dumps(d, allow_nan=False))
    assert back["time_to_merge"] is None and back["agent_defensive"] == [True, False, False]
    assert np.array(back["phi_mean"]).shape == (3, 3, 3) and back["trajectory"]["ego"][0] == [0, 0, 0, 0]
    assert "planner_ms" not in r.to_dict(timing=False)
