"""The paper's qualitative lane-change results (Sec. V-A, V-B), in closed loop.

All five scenes run once, together in one batch (probing planner, the shipped
defaults, seed 0; each episode ends 2 s after the merge). What is checked is
what the paper reports: who the ego merged in front of, the belief's ranking of
φ₂, B.2's detection of the switch, no collision (see docs/scenarios.md).
"""
import numpy as np
import pytest

from torchprobe.config import PlannerConfig
from torchprobe.runner import LoopConfig, run_episodes

SCENES = ["A.1", "A.2", "A.3", "B.1", "B.2"]


@pytest.fixture(scope="module")
def outcome():
    cfg = PlannerConfig(name="probing", guesses=("warm", "coast"))
    results = run_episodes(SCENES, cfg, seeds=[0] * len(SCENES), max_steps=250, loop=LoopConfig(), record=False)
    return dict(zip(SCENES, results))


def test_no_collision_and_every_scene_merges(outcome):
    for scene, r in outcome.items():
        assert not r.collision and r.success and r.fallbacks == 0, scene
        assert r.min_distance > 3.0, scene  # centre to centre: never closer than alongside in the next lane


def test_a1_belief_finds_the_defensive_trailing_vehicle(outcome):
    r = outcome["A.1"]
    assert r.agent_defensive.tolist() == [True, False, False]
    assert r.phi2_ranking[0] == 0  # the belief ranks its safety weight highest
    # learnt from its yielding (the prior's std on φ₂ is 0.2), not the prior
    assert r.phi_mean[:, 0, 1].max() > r.phi_mean[0, 0, 1] + 0.2
    assert r.phi_mean[-1, 0, 1] > r.phi_mean[0, 0, 1] + 0.1  # and kept it once the ego is in front


def test_a1_merges_in_front_of_the_defensive_trailing_vehicle(outcome):
    r = outcome["A.1"]
    assert r.merged_ahead_of == 0 and r.merged_behind == 1


def test_a3_merges_behind_the_last_vehicle(outcome):
    r = outcome["A.3"]
    assert not r.agent_defensive.any()
    assert r.merged_behind == 0 and r.merged_ahead_of == -1
    # nobody yielded: no agent's φ₂ rose above the prior
    assert (r.phi_mean[-1, :, 1] <= r.phi_mean[0, :, 1] + 0.05).all()


def test_b_scenes_merge_safely(outcome):
    # B.1: vehicle 1 is aggressive from 2 s on: "whatever is safe" (no collision, checked above)
    # B.2: the ego merges in the defensive period, in front of vehicle 1 (paper Fig. 5b)
    for scene in ("B.1", "B.2"):
        r = outcome[scene]
        assert r.success and r.phi2_ranking[0] == 0, scene  # vehicle 1 yielded while defensive
    r = outcome["B.2"]
    # merged by 7 s: the driver's decisions from step 70 on use the aggressive φ
    assert r.merged_ahead_of == 0 and r.time_to_merge <= 7.0 + 1e-9


def test_a2_merges_ahead_of_the_defensive_middle_vehicle(outcome):
    r = outcome["A.2"]
    assert r.agent_defensive.tolist() == [False, True, False]
    assert r.merged_ahead_of == 1 and r.merged_behind == 2
    assert r.phi2_ranking[0] == 1  # the belief ranks the middle driver's safety weight highest
    assert r.phi_mean[-1, 1, 1] > r.phi_mean[0, 1, 1] + 0.1  # learnt from its yielding


def test_b2_belief_detects_the_switch():
    """Paper Fig. 4b: vehicle 1's φ̂₂ tracks its switch to aggressive at 7 s (detected
    at about 7.7 s there). Detected = classified on the other side of the midpoint
    between the two types' φ₂ (0.25 / 0.6) within 1 s, having fallen by 0.2 at least.
    On seeds 0-2 the belief's P(defensive) reads the switch within the paper's 0.7 s."""
    cfg = PlannerConfig(name="probing", guesses=("warm", "coast"))
    rs = run_episodes("B.2", cfg, seeds=[0, 1, 2], max_steps=90, loop=LoopConfig(settle_time=None), record=False)
    assert all(x.switch_delay <= 0.7 + 1e-9 for x in rs), [x.switch_delay for x in rs]
    r = rs[0]
    phi2 = r.phi_mean[:, 0, 1]
    mid = 0.5 * (0.25 + 0.6)
    before, after = phi2[69], phi2[70:81]  # the driver decides with the new φ from step 70 on
    assert before > mid and after.min() < mid and before - after.min() > 0.2
    assert np.all(phi2[40:70] > mid)  # and it read the driver as defensive before
