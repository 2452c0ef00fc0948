"""A user model that raises becomes a ``model_error`` fallback (logged once), and
finite but insane outputs (huge means, huge σ, non-SPD covariances, bad
probabilities) become ``invalid_output``, for the external adapter, the learned
predictor and any predictor going through ``Predictor.finish``."""
from __future__ import annotations

import logging
import math

import pytest
import torch

from torchprobe.config import ConfigError
from torchprobe.observation import SceneObservation
from torchprobe.predictors import Predictor, PredictorOutput, check_history, fallback_prediction, make_predictor
from torchprobe.predictors.base import GENERIC_REASONS, PredictorConfig

ADAPTER_LOGGER = "torchprobe.predictors.adapter"


def scene(build, dtype=torch.float64):
    """One scene, agents at x = 0, 10, 20 m along +x at 5 m/s; slot 3 is padding full of NaN."""
    rows = [build.cv_history(10.0 * i, 0.0, 0.0, 5.0) for i in range(4)]
    hist = torch.stack(rows)[None].clone()
    hist[0, 3] = math.nan
    am = torch.tensor([[True, True, True, False]])
    return build.make_obs(hist, build.straight_lanes(torch.zeros(1, 4)), agent_mask=am).to(dtype=dtype)


def cv_model(K=2, T=25, dt=0.1):
    """(traj, logits) of constant velocity in the agent frame, σ = 1 m."""

    def model(obs):
        B, N = obs.agent_mask.shape
        v = obs.history[:, :, -1, 3]
        t = torch.arange(1, T + 1, dtype=obs.history.dtype) * dt
        traj = torch.zeros(B, N, K, T, 5, dtype=obs.history.dtype)
        traj[..., 0] = v[:, :, None, None] * t
        return traj, torch.zeros(B, N, K, dtype=obs.history.dtype)

    return model


def assert_safe(out, obs):
    m = out.mixture
    m.validate()
    for t in (m.means, m.covs, m.probs):
        assert bool(torch.isfinite(t).all())
    for k, v in out.reason.items():
        assert bool((v <= out.fallback).all()), k
        assert not bool(v[~obs.agent_mask].any()), k


# --------------------------------------------------------------------------- model_error


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_raising_model_falls_back_and_logs_once(build, caplog, dtype):
    obs = scene(build, dtype)
    calls = []

    def broken(o):
        calls.append(1)
        raise RuntimeError("CUDA out of memory (simulated)")

    p = make_predictor("external", model=broken, num_modes=2)
    with caplog.at_level(logging.WARNING, logger=ADAPTER_LOGGER):
        for _ in range(4):
            out = p.predict(obs)
            assert_safe(out, obs)
            assert out.reason["model_error"][0].tolist() == [True, True, True, False]
            assert out.fallback[0].tolist() == [True, True, True, False]
            assert not bool(out.reason["invalid_output"].any())
            fb = fallback_prediction(obs, 2, 25, 0.1)
            assert torch.equal(out.mixture.means[0, :3], fb.means[0, :3])
            assert torch.equal(out.mixture.covs[0, :3], fb.covs[0, :3])
    assert len(calls) == 4 and p.model_errors == 4
    recs = [r for r in caplog.records if r.name == ADAPTER_LOGGER]
    assert len(recs) == 1, [r.getMessage() for r in recs]
    rec = recs[0]
    assert rec.levelno == logging.WARNING
    assert "RuntimeError" in rec.getMessage() and "CUDA out of memory (simulated)" in rec.getMessage()
    assert "model_error" in rec.getMessage()
    assert rec.exc_info is not None and rec.exc_info[0] is RuntimeError


def test_model_error_only_on_the_failing_call(build, caplog):
    obs = scene(build)
    good = cv_model()
    state = {"n": 0}

    def flaky(o):
        state["n"] += 1
        if state["n"] in (2, 4, 6):
            raise ValueError(f"bad batch {state['n']}")
        return good(o)

    p = make_predictor("external", model=flaky, num_modes=2)
    other = make_predictor("external", model=flaky, num_modes=2)
    with caplog.at_level(logging.WARNING, logger=ADAPTER_LOGGER):
        flags = []
        for _ in range(4):
            out = p.predict(obs)
            assert_safe(out, obs)
            flags.append(bool(out.reason["model_error"].any()))
            if not flags[-1]:
                assert not bool(out.fallback.any())
                assert float(out.mixture.means[0, 0, 0, 0, 0]) == pytest.approx(0.5)
        out = other.predict(obs)  # call 5 works; call 6 raises in a second adapter: logged for it too
        assert not bool(out.fallback.any())
        state["n"] = 5
        assert bool(other.predict(obs).reason["model_error"][0, :3].all())
    assert flags == [False, True, False, True]
    assert (p.model_errors, other.model_errors) == (2, 1)
    msgs = [r.getMessage() for r in caplog.records if r.name == ADAPTER_LOGGER]
    assert len(msgs) == 2 and "ValueError: bad batch 2" in msgs[0] and "bad batch 6" in msgs[1]


def test_model_error_with_a_module_and_grad(build):
    class Net(torch.nn.Module):
        def forward(self, obs):
            raise IndexError("index 7 is out of bounds")

    for no_grad in (True, False):
        p = make_predictor("external", model=Net(), num_modes=3, no_grad=no_grad)
        out = p.predict(scene(build, torch.float32))
        assert out.reason["model_error"][0].tolist() == [True, True, True, False]


def test_interrupts_are_not_swallowed(build):
    def interrupted(o):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        make_predictor("external", model=interrupted).predict(scene(build))


def test_wrong_output_shape_still_raises(build):
    """A shape mismatch is a programming error, not a model_error."""
    p = make_predictor("external", model=cv_model(K=2), num_modes=3)
    with pytest.raises(ValueError, match="model traj: expected shape"):
        p.predict(scene(build))


def test_model_error_is_a_generic_reason():
    assert "model_error" in GENERIC_REASONS and "invalid_output" in GENERIC_REASONS


# --------------------------------------------------------------------------- insane outputs, external


def tweaked(fn, K=2):
    base = cv_model(K=K)

    def model(o):
        traj, logits = base(o)
        fn(traj, logits)
        return traj, logits

    return model


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("value", [1e30, -1e30, 2000.0])
def test_huge_means_are_invalid_output(build, dtype, value):
    obs = scene(build, dtype)

    def fn(traj, logits):
        traj[0, 1, 1, 7, 0] = value  # one mode, one step of agent 1

    out = make_predictor("external", model=tweaked(fn), num_modes=2).predict(obs)
    assert_safe(out, obs)
    assert out.reason["invalid_output"][0].tolist() == [False, True, False, False]
    assert out.fallback[0].tolist() == [False, True, False, False]
    d = (out.mixture.means[0, :3] - obs.history[0, :3, -1, None, None, :2]).norm(dim=-1)
    assert float(d.max()) < 20.0  # the fallback replaced it (5 m/s for 2.5 s)


def test_mean_bound_is_a_config_field(build):
    obs = scene(build)

    def fn(traj, logits):
        traj[0, 1, :, -1, 0] = 900.0  # 900 m ahead: within the default 1 km

    assert not bool(make_predictor("external", model=tweaked(fn), num_modes=2).predict(obs).fallback.any())
    strict = make_predictor("external", model=tweaked(fn), num_modes=2, max_mean_distance=500.0)
    assert strict.predict(obs).reason["invalid_output"][0].tolist() == [False, True, False, False]
    assert PredictorConfig().max_mean_distance == 1000.0 and PredictorConfig().max_sigma == 1000.0
    for name in ("max_mean_distance", "max_sigma"):
        with pytest.raises(ConfigError, match=rf"external.{name}: expected a value > 0"):
            make_predictor("external", model=cv_model(), **{name: 0.0})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_huge_sigma_is_invalid_output(build, dtype):
    obs = scene(build, dtype)

    def fn(traj, logits):
        traj[0, 2, 0, 3, 2] = math.log(1e9)  # σx = 1e9 m

    # the default log σ clamp (MTR's, σ <= 148 m) already tames it; a raised clamp lets it through to the check
    tame = make_predictor("external", model=tweaked(fn), num_modes=2).predict(obs)
    assert not bool(tame.fallback.any())
    p = make_predictor("external", model=tweaked(fn), num_modes=2, log_sigma_max=30.0)
    out = p.predict(obs)
    assert_safe(out, obs)
    assert out.reason["invalid_output"][0].tolist() == [False, False, True, False]


def test_nan_logits_are_invalid_output(build):
    obs = scene(build)

    def fn(traj, logits):
        logits[0, 0, 1] = math.nan

    out = make_predictor("external", model=tweaked(fn), num_modes=2).predict(obs)
    assert_safe(out, obs)
    assert out.reason["invalid_output"][0].tolist() == [True, False, False, False]


def test_padding_output_is_never_checked(build):
    obs = scene(build)

    def fn(traj, logits):
        traj[0, 3] = 1e30
        logits[0, 3] = math.nan

    out = make_predictor("external", model=tweaked(fn), num_modes=2).predict(obs)
    assert_safe(out, obs)
    assert not bool(out.fallback.any())


# --------------------------------------------------------------------------- insane outputs, any predictor


class Raw(Predictor):
    """A predictor whose raw output the test sets (through finish, as every predictor)."""

    name = "raw"

    def __init__(self, edit, **kw):
        super().__init__(**kw)
        self.edit = edit

    def predict(self, obs: SceneObservation, state=None) -> PredictorOutput:
        h = check_history(obs, self.config.min_history)
        B, N = obs.agent_mask.shape
        K, T = self.num_modes, self.horizon
        means = h.current[:, :, None, None, :2].expand(B, N, K, T, 2).clone()
        covs = torch.eye(2, dtype=means.dtype).expand(B, N, K, T, 2, 2).clone()
        probs = torch.full((B, N, K), 1.0 / K, dtype=means.dtype)
        self.edit(means, covs, probs)
        return self.finish(obs, means, covs, probs, h.reason)


def _sigma(m, c, p):
    c[0, 0, 1, 4] = 1e18 * torch.eye(2, dtype=c.dtype)  # σ = 1e9 m


def _not_spd(m, c, p):
    c[0, 0, 2, 0] = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=c.dtype)  # eigenvalues 3, -1


def _neg_var(m, c, p):
    c[0, 0, 0, 0] = -torch.eye(2, dtype=c.dtype)


def _nan_prob(m, c, p):
    p[0, 0, 1] = math.nan


def _neg_prob(m, c, p):
    p[0, 0] = torch.tensor([1.5, -0.5, 0.0], dtype=p.dtype)


def _short_sum(m, c, p):
    p[0, 0] = torch.tensor([0.2, 0.2, 0.1], dtype=p.dtype)


def _far(m, c, p):
    m[0, 0, 0, -1, 1] = 1e30


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("edit", [_sigma, _not_spd, _neg_var, _nan_prob, _neg_prob, _short_sum, _far])
def test_finish_flags_insane_rows(build, edit, dtype):
    obs = scene(build, dtype)
    out = Raw(edit).predict(obs)
    assert_safe(out, obs)
    assert out.reason["invalid_output"][0].tolist() == [True, False, False, False]
    assert out.fallback[0].tolist() == [True, False, False, False]


def test_finish_passes_sane_rows(build):
    obs = scene(build)
    out = Raw(lambda m, c, p: None).predict(obs)
    assert not bool(out.fallback.any()) and not bool(out.reason["invalid_output"].any())


@pytest.mark.parametrize("name", ["glk", "glk_speed", "constant_velocity"])
def test_builtin_predictors_raise_no_false_alarms(build, name):
    """Normal scenes, a long horizon at highway speed: within the bounds, nothing flagged."""
    rows = [build.cv_history(0.0, 0.0, 0.0, 35.0), build.cv_history(40.0, 4.0, 0.0, 30.0)]
    obs = build.make_obs(torch.stack(rows)[None], build.straight_lanes(torch.tensor([[0.0, 4.0]]), x_range=(-50, 3000)))
    p = make_predictor(name, horizon=200)  # 20 s at 35 m/s: 700 m
    out = p.predict(obs, p.init_state(1, 2, dtype=torch.float64))
    assert not bool(out.fallback.any()), {k: v.tolist() for k, v in out.reason.items()}


# --------------------------------------------------------------------------- learned predictor


class _Wrap(torch.nn.Module):
    """The learned network with its output spoiled for agent 0 of every scene."""

    def __init__(self, net, spoil):
        super().__init__()
        self.net, self.spoil = net, spoil
        self.cfg = net.cfg

    def forward(self, feats, cv):
        traj, logits = self.net(feats, cv)
        self.spoil(traj, logits)
        return traj, logits


@pytest.mark.parametrize("spoil", [
    lambda t, lg: t[:, 0, :, :, 0].fill_(1e30),
    lambda t, lg: t[:, 0, 1, 3, 1].fill_(-5e3),
    lambda t, lg: lg[:, 0, 0].fill_(math.nan),
])
def test_learned_insane_outputs_are_invalid_output(build, spoil):
    obs = scene(build, torch.float32)
    p = make_predictor("learned")
    clean = p.predict(obs)
    assert not bool(clean.fallback.any())
    p.model = _Wrap(p.model, spoil)
    out = p.predict(obs)
    assert_safe(out, obs)
    assert out.reason["invalid_output"][0].tolist() == [True, False, False, False]
    assert torch.equal(out.mixture.means[0, 1:3], clean.mixture.means[0, 1:3])
