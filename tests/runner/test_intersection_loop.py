"""The closed loop on the intersection scenes: route candidates, crossing metrics,
batch == single, and no lane-change/intersection mixing in one batch."""
import math

import numpy as np
import pytest

from torchprobe.config import BeliefConfig, PlannerConfig
from torchprobe.runner import LoopConfig, run_episodes

CFG = PlannerConfig(name="probing", iterations=6, guesses=("warm", "coast"))
BELIEF = BeliefConfig(num_particles=32)
LOOP = LoopConfig(predictor="glk", belief=BELIEF, prefill_history=False, settle_time=None)


@pytest.fixture(scope="module")
def batch():
    return run_episodes("intersection_mc", CFG, seeds=[0, 1], loop=LOOP, max_steps=8)


def test_runs_with_route_candidates(batch):
    for r in batch:
        assert r.steps == 8 and not r.collision and r.fallbacks == 0
        assert math.isnan(r.time_to_cross) and math.isnan(r.gap_ahead) and r.merged_ahead_of == -1
        assert (r.candidate >= 0).all() and (r.candidate < 3).all()  # go / slow / stop
        assert r.phi_mean.shape == (9, 7, 3) and np.isfinite(r.phi_mean).all()
        assert np.isfinite(r.trajectory["controls"]).all()
        assert r.trajectory["ego"][-1, 3] > 2.0  # it drives on (the route speed is 8.5 m/s)


def test_batch_equals_single(batch):
    single = run_episodes("intersection_mc", CFG, seeds=[1], loop=LOOP, max_steps=8)[0]
    a, b = batch[1].to_dict(timing=False), single.to_dict(timing=False)
    for k in a:
        if isinstance(a[k], float):
            assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-4), k
        elif k != "phi_mean":
            assert a[k] == b[k], k
    assert np.allclose(np.array(a["phi_mean"]), np.array(b["phi_mean"]), atol=1e-4)


def test_scene_kinds_do_not_mix():
    with pytest.raises(ValueError, match="cannot share a batch"):
        run_episodes(["A.1", "intersection"], CFG, seeds=[0, 0], loop=LOOP, max_steps=1)
