"""glk_speed: GLK's lane-keeping path re-timed per constant acceleration."""
import math

import pytest
import torch

from torchprobe.config import ConfigError
from torchprobe.predictors import make_predictor
from torchprobe.predictors.speed_modes import speed_profile


def _integrate(v0, a, T, dt, vmax, sub=1000):
    """Reference: forward-Euler with fine sub-steps, speed clamped to [0, vmax]."""
    s, v, out_s, out_v = 0.0, v0, [], []
    h = dt / sub
    for _ in range(T):
        for _ in range(sub):
            v_next = min(max(v + a * h, 0.0), vmax)
            s += 0.5 * (v + v_next) * h
            v = v_next
        out_s.append(s)
        out_v.append(v)
    return out_s, out_v


@pytest.mark.parametrize("v0,a", [(6.0, -2.5), (6.0, 0.0), (6.0, 1.5), (1.0, -3.0), (39.5, 2.0)])
def test_speed_profile_matches_integration(v0, a):
    T, dt, vmax = 25, 0.1, 40.0
    s, v = speed_profile(torch.tensor([[v0]], dtype=torch.float64), torch.tensor([a], dtype=torch.float64),
                         torch.arange(1, T + 1, dtype=torch.float64) * dt, vmax)
    ref_s, ref_v = _integrate(v0, a, T, dt, vmax)
    assert torch.allclose(s[0, 0, 0], torch.tensor(ref_s, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(v[0, 0, 0], torch.tensor(ref_v, dtype=torch.float64), atol=1e-6)


def _obs(build, speeds_now, speeds_before, dt=0.1):
    """One scene, agents on y = 4 moving along +x; the last history step at speeds_now."""
    rows = []
    for i, (vn, vb) in enumerate(zip(speeds_now, speeds_before)):
        h = build.cv_history(10.0 * i, 4.0, 0.0, vb, H=5)
        h[-1, 3] = vn
        h[-1, 0] = h[-2, 0] + 0.5 * (vn + vb) * dt
        rows.append(h)
    hist = torch.stack(rows)[None]
    return build.make_obs(hist, build.straight_lanes(torch.full((1, len(rows)), 4.0)))


def test_modes_are_retimed_keep_path(build):
    p = make_predictor("glk_speed")
    obs = _obs(build, [6.0], [6.0])
    out = p(obs)
    m = out.mixture.means[0, 0]  # (K, T, 2)
    t = torch.arange(1, 26, dtype=torch.float64) * 0.1
    x0 = obs.current[0, 0, 0]
    s, _ = speed_profile(torch.tensor([[6.0]], dtype=torch.float64),
                         torch.tensor(p.config.accelerations, dtype=torch.float64), t, 40.0)
    # on a straight lane along +x, the mode k's x is x0 + s_k(t) and y stays on the lane
    assert torch.allclose(m[..., 0] - x0, s[0, 0], atol=1e-3)
    assert torch.allclose(m[..., 1], torch.full_like(m[..., 1], 4.0), atol=1e-3)
    assert out.mixture.probs.shape == (1, 1, 3)
    assert torch.allclose(out.mixture.probs.sum(-1), torch.ones(1, 1, dtype=torch.float64))


def test_observed_braking_raises_the_yield_mode(build):
    p = make_predictor("glk_speed")
    state = p(_obs(build, [6.0, 6.0], [6.0, 6.0])).state
    # agent 0 braked at the yield mode's deceleration during the step, agent 1 held its speed
    acc = torch.tensor(p.config.accelerations, dtype=torch.float64)
    braked = 6.0 + float(acc[0]) * 0.1
    out = p(_obs(build, [braked, 6.0], [6.0, 6.0]), state)
    probs, ll = out.mixture.probs[0], out.mode_log_likelihood[0]
    assert out.mode_log_likelihood_mask.all()
    assert probs[0].argmax() == 0 and probs[1].argmax() == 1
    # the likelihood is the Gaussian of the observed speed around each mode's 1-step speed
    sig = p.config.speed_sigma
    want = -0.5 * ((braked - (6.0 + acc * 0.1)) / sig) ** 2 - math.log(sig * math.sqrt(2 * math.pi))
    assert torch.allclose(ll[0], want, atol=1e-9)
    assert (probs >= p.config.floor - 1e-12).all()


def test_batch_equals_single(build):
    p = make_predictor("glk_speed")
    a, b = _obs(build, [6.0, 5.0], [6.0, 5.2]), _obs(build, [3.0, 7.0], [3.1, 6.9])
    both = p(type(a)(torch.cat([a.history, b.history]), torch.cat([a.history_mask, b.history_mask]),
                     torch.cat([a.agent_mask, b.agent_mask]), torch.cat([a.ego, b.ego]),
                     type(a.lanes)(torch.cat([a.lanes.centerlines, b.lanes.centerlines]),
                                   torch.cat([a.lanes.widths, b.lanes.widths]),
                                   torch.cat([a.lanes.mask, b.lanes.mask])), a.dt))
    one = p(b)
    assert torch.allclose(both.mixture.means[1], one.mixture.means[0])
    assert torch.allclose(both.mixture.probs[1], one.mixture.probs[0])


def test_troubled_input_falls_back_finite(build):
    out = make_predictor("glk_speed")(build.troubled_obs())
    assert torch.isfinite(out.mixture.means).all() and torch.isfinite(out.mixture.covs).all()
    assert out.fallback[0, 1] and out.fallback[1, 1]


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="num_modes"):
        make_predictor("glk_speed", accelerations=(-1.0, 0.0))
    with pytest.raises(ConfigError, match="accelerations"):
        make_predictor("glk_speed", accelerations=(0.0, -1.0, 1.0))
    with pytest.raises(ConfigError, match="speed_sigma"):
        make_predictor("glk_speed", speed_sigma=0.0)
