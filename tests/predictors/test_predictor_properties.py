"""Property-based tests (Hypothesis): whatever an external model returns, or
raises, the adapter's output is a valid mixture, finite, with every garbage
agent flagged as a fallback; and every predictor survives random histories."""
from __future__ import annotations

import math

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchprobe.predictors import make_predictor

BUDGET = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

K, T = 2, 8
value = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.floats(-50, 50),
                  st.sampled_from([1e30, -1e30, 1e9, math.nan, math.inf, -math.inf, 0.0]))


def scene(build, n, dtype):
    hist = torch.stack([build.cv_history(10.0 * i, 0.0, 0.0, 5.0) for i in range(n)])[None]
    return build.make_obs(hist, build.straight_lanes(torch.zeros(1, n))).to(dtype=dtype)


def assert_valid(out, obs):
    m = out.mixture
    m.validate()
    for t in (m.means, m.covs, m.probs):
        assert bool(torch.isfinite(t).all())
    assert not bool(out.fallback[~obs.agent_mask].any())


@BUDGET
@given(n=st.integers(1, 3), dtype=st.sampled_from([torch.float32, torch.float64]),
       poke=st.lists(st.tuples(st.integers(0, 10 ** 6), value), max_size=4),
       logit=st.lists(value, min_size=K, max_size=K), raises=st.booleans())
def test_external_output_is_valid_whatever_the_model_returns(build, n, dtype, poke, logit, raises):
    obs = scene(build, n, dtype)

    def model(o):
        if raises:
            raise RuntimeError("user model failed")
        traj = torch.zeros(1, n, K, T, 5, dtype=dtype)
        traj[..., 0] = torch.arange(1, T + 1, dtype=dtype) * 0.5
        flat = traj.view(-1)
        for i, v in poke:
            flat[i % flat.numel()] = v
        return traj, torch.tensor(logit, dtype=dtype).expand(1, n, K).clone()

    pred = make_predictor("external", model=model, horizon=T, num_modes=K)
    out = pred.predict(obs)
    assert_valid(out, obs)
    if raises:
        assert bool(out.reason["model_error"].all())


@BUDGET
@given(name=st.sampled_from(["constant_velocity", "glk", "glk_speed"]),
       poke=st.lists(st.tuples(st.integers(0, 10 ** 6), value), max_size=4),
       dtype=st.sampled_from([torch.float32, torch.float64]))
def test_predictors_survive_garbage_histories(build, name, poke, dtype):
    obs = scene(build, 3, dtype)
    hist = obs.history.clone()
    flat = hist.view(-1)
    for i, v in poke:
        flat[i % flat.numel()] = v
    obs = type(obs)(history=hist, history_mask=obs.history_mask, agent_mask=obs.agent_mask, ego=obs.ego,
                    lanes=obs.lanes, dt=obs.dt)
    out = make_predictor(name, horizon=T).predict(obs)
    assert_valid(out, obs)
