"""Episode metrics on hand-made trajectories, every number worked out by hand."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from torchprobe.runner.metrics import (EpisodeResult, episode_metrics, jerk_metrics, merge_gaps, result_from_dict,
                                       safety_metrics)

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


def one_step(ego, *agents):
    """ego (4,) and agents (4,) each -> (1, 4), (1, N, 4), all real."""
    return np.array([ego], float), np.array([list(agents)], float).reshape(1, -1, 4), np.ones(len(agents), bool)


def test_min_gap_by_hand():
    # nose to tail, heading 0: centres 8 m apart, half-lengths 2.5 + 2.5 -> gap 3
    assert safety_metrics(*one_step([0, 0, 0, 5], [8, 0, 0, 5]))[0] == pytest.approx(3.0)
    # the agent turned 90°: its body spans x 7..9, y -2.5..2.5; the ego's nose at x = 2.5 -> gap 4.5
    assert safety_metrics(*one_step([0, 0, 0, 5], [8, 0, math.pi / 2, 5]))[0] == pytest.approx(4.5)
    # side by side in the next lane, 4 m apart, half-widths 1 + 1 -> gap 2
    assert safety_metrics(*one_step([0, 0, 0, 5], [0, 4, 0, 5]))[0] == pytest.approx(2.0)
    # corner to corner: offsets (7, 4) -> (7 - 5, 4 - 2) = (2, 2) -> gap sqrt(8)
    assert safety_metrics(*one_step([0, 0, 0, 5], [7, 4, 0, 5]))[0] == pytest.approx(math.sqrt(8.0))
    # the smallest over steps and agents: step 1 has the 2 m pair
    ego = np.array([[0, 0, 0, 5], [0, 0, 0, 5]], float)
    agents = np.array([[[10, 0, 0, 5], [0, 8, 0, 5]], [[10, 0, 0, 5], [0, 4, 0, 5]]], float)
    assert safety_metrics(ego, agents, np.array([True, True]))[0] == pytest.approx(2.0)


def test_min_ttc_by_hand():
    # the ego at 7 m/s closes on an agent at 5 m/s 9 m ahead: gap 4 m, closing 2 m/s -> 2 s
    gap, ttc = safety_metrics(*one_step([0, 0, 0, 7], [9, 0, 0, 5]))
    assert (gap, ttc) == (pytest.approx(4.0), pytest.approx(2.0))
    # head-on: agent 14 m ahead at heading π, 5 m/s each way: gap 9 m, closing 10 m/s -> 0.9 s
    assert safety_metrics(*one_step([0, 0, 0, 5], [14, 0, math.pi, 5]))[1] == pytest.approx(0.9)
    # along the line of centres only: offset (3, 4) (distance 5), the agent at 3 m/s heading -y
    # -> closing = -(3, 4)·(0, -3) / 5 = 2.4 m/s; its body spans x 2..4, y 1.5..6.5, the ego's
    # x -2.5..2.5, y -1..1 -> gap 1.5 - 1 = 0.5 m -> 0.5/2.4 s
    gap, ttc = safety_metrics(*one_step([0, 0, 0, 0], [3, 4, -math.pi / 2, 3]))
    assert (gap, ttc) == (pytest.approx(0.5), pytest.approx(0.5 / 2.4))
    # opening (the agent faster), the same speed, or closing at only 0.05 m/s: never closing -> inf
    for v_agent in (6.0, 5.0, 4.95):
        assert safety_metrics(*one_step([0, 0, 0, 5], [9, 0, 0, v_agent]))[1] == math.inf
    # overlapping boxes: gap 0 and TTC 0, even without closing
    assert safety_metrics(*one_step([0, 0, 0, 5], [4, 0.5, 0, 6])) == (0.0, 0.0)
    # the soonest over steps and agents. Step 0: agent 0 4 m at 2 m/s -> 2 s, agent 1 (stopped)
    # 15 m at 7 m/s -> 15/7 s; step 1: agent 0 3.8 m at 2 m/s -> 1.9 s, agent 1 8 m at 7 m/s -> 8/7 s
    ego = np.array([[0, 0, 0, 7], [0.7, 0, 0, 7]], float)
    agents = np.array([[[9, 0, 0, 5], [20, 0, 0, 0]], [[9.5, 0, 0, 5], [13.7, 0, 0, 0]]], float)
    assert safety_metrics(ego, agents, np.array([True, True]))[1] == pytest.approx(8.0 / 7.0)


def test_safety_metrics_skip_padding_and_absent_agents():
    ego = np.array([[0, 0, 0, 5], [0.5, 0, 0, 5]], float)
    agents = np.array([[[6, 0, 0, 5], [0, 0, 0, 0]], [[np.nan] * 4, [0, 0, 0, 0]]], float)
    # slot 1 is padding at the ego's own position (would overlap); agent 0 left the scene at step 1
    gap, ttc = safety_metrics(ego, agents, np.array([True, False]))
    assert gap == pytest.approx(1.0) and ttc == math.inf
    # no agent at all, or none ever present: NaN
    assert all(math.isnan(v) for v in safety_metrics(ego, agents, np.array([False, False])))
    assert all(math.isnan(v) for v in safety_metrics(ego, np.zeros((2, 0, 4)), np.zeros(0, bool)))
    agents[0, 0] = np.nan
    assert all(math.isnan(v) for v in safety_metrics(ego, agents, np.array([True, False])))


def test_episode_metrics_has_min_gap_and_ttc():
    ego, agents, in_lane, crashed = scene([False, False, False, True, True])
    # the agents stand still (speed 0), the ego drives at 6 m/s along x. Agent 0 only: 8 m behind,
    # 4 - y across (y = 0, 1, 2, 3, 4): gap 3 once the bodies overlap sideways (y >= 2); opening -> inf
    m = episode_metrics(ego, agents, np.array([True, False]), in_lane, crashed, DT, target_lane_y=4.0)
    assert m["min_gap"] == pytest.approx(3.0) and m["min_ttc"] == math.inf
    # with agent 1: at step 2 it is at offset (3, 2), bodies 3 < 5 apart along x and 2 = 1 + 1
    # across: touching, which counts as overlap -> gap 0 and TTC 0
    m = episode_metrics(ego, agents, np.array([True, True]), in_lane, crashed, DT, target_lane_y=4.0)
    assert m["min_gap"] == 0.0 and m["min_ttc"] == 0.0
    m = episode_metrics(ego, agents, np.array([False, False]), in_lane, crashed, DT, target_lane_y=4.0)
    assert math.isnan(m["min_gap"]) and math.isnan(m["min_ttc"])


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


def test_safety_fields_round_trip_and_old_lines_load():
    kw = dict(scene="A.1", seed=0, planner="probing", predictor="glk", steps=2, duration=0.2, terminated=False,
              truncated=True, success=False, collision=False, time_to_merge=math.nan, merge_step=-1,
              gap_ahead=math.nan, gap_behind=math.nan, merged_ahead_of=-1, merged_behind=-1, mean_speed=6.0,
              mean_jerk=0.0, mean_angular_jerk=0.0, min_distance=7.0, fallbacks=0, constraint_violation=0.0,
              planner_ms=1.0, wall_s=1.0, agent_phi=np.ones((1, 3)), agent_defensive=np.array([True]),
              phi_mean=np.zeros((3, 1, 3)), phi2_ranking=[0], candidate=np.array([1, 1]))

    def line(r):
        return json.loads(json.dumps(r.to_dict(), allow_nan=False))

    # finite values as they are; inf (never closing) written as null and read back as inf
    for gap, ttc in ((2.0, 1.5), (2.0, math.inf)):
        back = result_from_dict(line(EpisodeResult(**kw, min_gap=gap, min_ttc=ttc, safety_interventions=3)))
        assert (back.min_gap, back.min_ttc, back.safety_interventions) == (gap, ttc, 3)
    # no agent: both NaN, null in the line, NaN again
    d = line(EpisodeResult(**kw))
    assert d["min_gap"] is None and d["min_ttc"] is None and d["safety_interventions"] == 0
    back = result_from_dict(d)
    assert math.isnan(back.min_gap) and math.isnan(back.min_ttc)
    # a line written before the safety metrics existed: the defaults
    for k in ("min_gap", "min_ttc", "safety_interventions"):
        d.pop(k)
    back = result_from_dict(d)
    assert math.isnan(back.min_gap) and math.isnan(back.min_ttc) and back.safety_interventions == 0
