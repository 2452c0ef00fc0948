"""The paper's qualitative lane-change results (Sec. V-A, V-B), in closed loop.

All five scenes on seeds 0-4, together in one batch (probing planner, the
shipped defaults; each episode ends 2 s after the merge). What is checked is
what the paper reports: who the ego merged in front of, the belief's ranking of
φ₂, B.2's detection of the switch, no collision (see docs/scenarios.md; seeds
0-19 in docs/evaluation.md). Safety and the belief are checked on every seed;
the merge outcome may miss on one episode of the 25 (A.1's belief is then not
ranked: the ego never drew the defensive driver's yield), because a few seeds sit on
a knife-edge that rounding moves: on seeds 0-19 two builds of the same code
(the x86-64 baseline and AVX2/FMA) differ in 1 of 100 outcomes, and the
row-evaluation speed-ups that changed only rounding in 3 more (docs/scenarios.md).
"""
import numpy as np
import pytest

from torchprobe.config import PlannerConfig
from torchprobe.runner import LoopConfig, run_episodes

SCENES = ["A.1", "A.2", "A.3", "B.1", "B.2"]
SEEDS = range(5)
#: merge outcomes allowed to miss, of the 25 episodes (see the module docstring)
MERGE_MISSES = 1
#: the paper's merge per scene: A.1 in front of the defensive trailing vehicle, A.2 in front
#: of the defensive middle one, A.3 (all aggressive) behind the last one, B.2 in front of
#: vehicle 1 by 7 s; B.1 whatever is safe
MERGE_OUTCOME = {"A.1": lambda r: r.merged_ahead_of == 0 and r.merged_behind == 1,
                 "A.2": lambda r: r.merged_ahead_of == 1 and r.merged_behind == 2,
                 "A.3": lambda r: r.merged_behind == 0 and r.merged_ahead_of == -1,
                 "B.1": lambda r: True,
                 "B.2": lambda r: r.merged_ahead_of == 0 and r.time_to_merge <= 7.0 + 1e-9}


@pytest.fixture(scope="module")
def outcomes():
    """scene -> the results of every seed."""
    cfg = PlannerConfig(name="probing", guesses=("warm", "coast"))
    runs = [(scene, seed) for scene in SCENES for seed in SEEDS]
    results = run_episodes([s for s, _ in runs], cfg, seeds=[k for _, k in runs], max_steps=250, loop=LoopConfig(),
                           record=False)
    out: dict = {scene: [] for scene in SCENES}
    for (scene, _), r in zip(runs, results):
        out[scene].append(r)
    return out


def _each(outcomes, scene: str):
    return [(f"{scene} seed {seed}", r) for seed, r in zip(SEEDS, outcomes[scene])]


def test_no_collision_and_every_scene_merges(outcomes):
    for scene in SCENES:
        for name, r in _each(outcomes, scene):
            assert not r.collision and r.success and r.fallbacks == 0, name
            # bumper to bumper (0.77-0.86 m at the closest on seeds 0-4, in A.1 and A.3)
            assert r.min_gap > 0.5, name


def _merged_as_the_paper(r) -> bool:
    return MERGE_OUTCOME[r.scene](r)


def test_a1_belief_finds_the_defensive_trailing_vehicle(outcomes):
    # where the ego dropped back behind every car (the knife-edge miss counted against
    # MERGE_MISSES) it never drew the defensive driver's yield, so there is nothing to learn
    for name, r in _each(outcomes, "A.1"):
        assert r.agent_defensive.tolist() == [True, False, False], name
        if not _merged_as_the_paper(r):
            continue
        assert r.phi2_ranking[0] == 0, name  # the belief ranks its safety weight highest
        # learnt from its yielding (the prior's std on φ₂ is 0.2), not the prior
        assert r.phi_mean[:, 0, 1].max() > r.phi_mean[0, 0, 1] + 0.2, name
        assert r.phi_mean[-1, 0, 1] > r.phi_mean[0, 0, 1] + 0.1, name  # and kept it once the ego is in front


def test_the_ego_merges_where_the_paper_says(outcomes):
    """A.1: in front of the defensive trailing vehicle; A.2: in front of the defensive
    middle one; A.3 (all aggressive): behind the last one; B.2: in front of vehicle 1
    by 7 s, in its defensive period (the driver's decisions from step 70 on use the
    aggressive φ). B.1: whatever is safe (checked above)."""
    misses = [f"{name}: in front of {r.merged_ahead_of}, behind {r.merged_behind} at {r.time_to_merge:.1f} s"
              for scene in MERGE_OUTCOME for name, r in _each(outcomes, scene) if not _merged_as_the_paper(r)]
    assert len(misses) <= MERGE_MISSES, misses


def test_a3_nobody_yields(outcomes):
    for name, r in _each(outcomes, "A.3"):
        assert not r.agent_defensive.any(), name
        # nobody yielded: no agent's φ₂ rose above the prior
        assert (r.phi_mean[-1, :, 1] <= r.phi_mean[0, :, 1] + 0.05).all(), name


def test_b_scenes_read_vehicle_1_yielding(outcomes):
    # B.1: vehicle 1 is aggressive from 2 s on, B.2 from 7 s on: in both it yielded while defensive
    for scene in ("B.1", "B.2"):
        for name, r in _each(outcomes, scene):
            assert r.success and r.phi2_ranking[0] == 0, name


def test_a2_belief_finds_the_defensive_middle_vehicle(outcomes):
    for name, r in _each(outcomes, "A.2"):
        assert r.agent_defensive.tolist() == [False, True, False], name
        assert r.phi2_ranking[0] == 1, name  # the belief ranks the middle driver's safety weight highest
        # learnt from its yielding (+0.34 to +0.51 at the most on seeds 0-4), and kept above the prior
        assert r.phi_mean[:, 1, 1].max() > r.phi_mean[0, 1, 1] + 0.2, name
        assert r.phi_mean[-1, 1, 1] > r.phi_mean[0, 1, 1] + 0.05, name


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
