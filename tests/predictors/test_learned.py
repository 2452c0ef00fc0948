"""The learned predictor: checkpoint loading and refusal, predictions on real env
observations, its fallbacks, and GLK / learned plugged into the planner by name."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

from torchprobe.config import ConfigError, PlannerConfig
from torchprobe.observation import AgentLanes, SceneObservation
from torchprobe.predictors import make_predictor
from torchprobe.predictors.learned import DEFAULT_CHECKPOINT, LearnedPredictor
from torchprobe.predictors.learned_model import (CHECKPOINT_VERSION, CheckpointError, ModelConfig, TrajectoryMLP,
                                                 checkpoint_digest, load_checkpoint, nearest_others, save_checkpoint)
from torchprobe.types import EgoState, GaussianMixture


def to_obs(o: dict, dtype=torch.float32) -> SceneObservation:
    f = dict(dtype=dtype)
    ln = o["lanes"]
    return SceneObservation(
        history=torch.as_tensor(o["history"], **f), history_mask=torch.as_tensor(o["history_mask"]),
        agent_mask=torch.as_tensor(o["agent_mask"]), ego=torch.as_tensor(o["ego"], **f),
        lanes=AgentLanes(torch.as_tensor(ln["centerlines"], **f), torch.as_tensor(ln["widths"], **f),
                         torch.as_tensor(ln["mask"])), dt=float(o["dt"]))


@pytest.fixture(scope="module")
def env_observations():
    """Observations of the first 6 steps of a Monte Carlo episode (H = 10; step 0 has
    one history entry) with the ego nosing towards the target lane."""
    from torchprobe.envs import make_env
    from torchprobe.envs.observe import HistoryBuffer, observe

    env = make_env("MC", seed=3)
    env.reset(seed=3)
    u = env.unwrapped
    buf = HistoryBuffer(u.scene.num_agents, 10)
    out = [observe(u, buf)]
    for _ in range(5):
        env.step(u.action_from_controls(0.0, 0.05))
        out.append(observe(u, buf))
    env.close()
    return out


# --------------------------------------------------------------------------- checkpoints


def test_shipped_checkpoint_small_and_weights_only():
    assert DEFAULT_CHECKPOINT.is_file(), "run `torchprobe predictors train` to produce the shipped checkpoint"
    assert DEFAULT_CHECKPOINT.stat().st_size < 2 * 1024 * 1024
    payload = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    assert payload["format"] == "torchprobe.learned_predictor" and payload["version"] == CHECKPOINT_VERSION
    assert (payload["config"]["num_modes"], payload["config"]["horizon"]) == (3, 25)
    model, extra = load_checkpoint(DEFAULT_CHECKPOINT, 3, 25)
    assert isinstance(model, TrajectoryMLP) and not model.training
    assert "metrics" in extra and math.isfinite(extra["metrics"]["val_min_ade"])


def test_random_bytes_refused(tmp_path):
    p = tmp_path / "noise.pt"
    p.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError,
                       match=r"noise.pt: not a valid torch checkpoint \(not a file written by torch.save"):
        load_checkpoint(p)
    with pytest.raises(ConfigError, match=r"learned.checkpoint: checkpoint .*noise.pt: not a valid torch checkpoint"):
        make_predictor("learned", checkpoint=str(p))


def test_missing_file_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"learned.checkpoint: checkpoint .*nope.pt: no such file"):
        make_predictor("learned", checkpoint=str(tmp_path / "nope.pt"))


def test_torch_file_of_another_format_refused(tmp_path):
    p = tmp_path / "other.pt"
    torch.save({"state_dict": TrajectoryMLP(ModelConfig()).state_dict()}, p)  # a bare state dict, not ours
    with pytest.raises(CheckpointError, match="not a torchprobe learned-predictor checkpoint"):
        load_checkpoint(p)
    torch.save(torch.zeros(3), p)
    with pytest.raises(CheckpointError, match="not a torchprobe learned-predictor checkpoint"):
        load_checkpoint(p)


class _Payload:
    """An arbitrary object: unpickling it would run code, so weights_only refuses it."""

    def __reduce__(self):
        return (print, ("unpickled!",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_pickled_objects_refused_by_weights_only(tmp_path, capsys):
    p = tmp_path / "evil.pt"
    torch.save({"format": "torchprobe.learned_predictor", "obj": _Payload()}, p)
    with pytest.raises(CheckpointError, match=r"not a valid torch checkpoint \(it holds objects other than tensors"
                                              r".*torch.load\(weights_only=True\) refuses"):
        load_checkpoint(p)
    assert "unpickled!" not in capsys.readouterr().out
    p.write_bytes(pickle.dumps({"format": "torchprobe.learned_predictor"}))  # plain pickle, not a torch zip
    with pytest.raises(CheckpointError, match="not a file written by torch.save"):
        load_checkpoint(p)


@pytest.mark.parametrize("cfg,match", [
    (ModelConfig(num_modes=2), r"trained for K = 2 modes, asked for K = 3"),
    (ModelConfig(horizon=10), r"trained for T = 10 steps, asked for T = 25"),
])
def test_other_k_or_t_refused(tmp_path, cfg, match):
    p = tmp_path / "small.pt"
    save_checkpoint(p, TrajectoryMLP(cfg))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(p, num_modes=3, horizon=25)
    with pytest.raises(ConfigError, match="learned.checkpoint: .*" + match):
        make_predictor("learned", checkpoint=str(p))
    # it does load for the K and T it was trained for
    p2 = make_predictor("learned", checkpoint=str(p), num_modes=cfg.num_modes, horizon=cfg.horizon)
    assert (p2.num_modes, p2.horizon) == (cfg.num_modes, cfg.horizon)


def test_version_dt_and_weights_mismatch_refused(tmp_path):
    p = tmp_path / "v.pt"
    save_checkpoint(p, TrajectoryMLP(ModelConfig()))
    payload = torch.load(p, weights_only=True)
    payload["version"] = CHECKPOINT_VERSION + 1
    torch.save(payload, p)
    with pytest.raises(CheckpointError, match=f"format version {CHECKPOINT_VERSION + 1}"):
        load_checkpoint(p)
    payload["version"] = CHECKPOINT_VERSION
    payload["state_dict"] = TrajectoryMLP(ModelConfig(hidden=8)).state_dict()
    payload["sha256"] = checkpoint_digest(payload["config"], payload["state_dict"])  # signed, but the wrong size
    torch.save(payload, p)
    with pytest.raises(CheckpointError, match="weights do not match the architecture"):
        load_checkpoint(p)
    save_checkpoint(p, TrajectoryMLP(ModelConfig(dt=0.2)))
    with pytest.raises(ConfigError, match=r"trained at dt = 0.2 s, asked for 0.1 s"):
        make_predictor("learned", checkpoint=str(p))


# --------------------------------------------------------------------------- predictions


def test_prediction_on_env_observation(env_observations):
    p = make_predictor("learned")
    assert isinstance(p, LearnedPredictor)
    obs = to_obs(env_observations[-1])
    out = p.predict(obs)
    m = out.mixture
    m.validate()
    assert tuple(m.means.shape) == (1, 3, 3, 25, 2) and tuple(m.covs.shape) == (1, 3, 3, 25, 2, 2)
    assert not bool(out.fallback.any())
    assert torch.allclose(m.probs.sum(-1), torch.ones(1, 3))
    # the agents drive along +x in their lane at ~6 m/s: every mode ends ahead, near the lane
    cur = obs.history[0, :, -1]
    ahead = m.means[0, :, :, -1, 0] - cur[:, None, 0]
    assert bool((ahead > 5).all() & (ahead < 30).all())
    assert bool(((m.means[0, :, :, -1, 1] - cur[:, None, 1]).abs() < 2.0).all())
    # float64 observations give the same prediction in float64
    out64 = p.predict(to_obs(env_observations[-1], torch.float64))
    assert out64.mixture.means.dtype == torch.float64
    assert torch.allclose(out64.mixture.means.float(), m.means, atol=1e-3)


def test_fallback_for_short_history_and_nan(env_observations):
    p = make_predictor("learned")
    first = p.predict(to_obs(env_observations[0]))  # one history entry: fewer than min_history = 2
    first.mixture.validate()
    assert bool(first.reason["short_history"].all() & first.fallback.all())
    assert torch.equal(first.mixture.means, p.fallback(to_obs(env_observations[0])).means)

    obs = to_obs(env_observations[-1])
    h = obs.history.clone()
    h[0, 1, -1, 3] = math.nan  # agent 1: NaN speed now
    h[0, 2, -3] = math.inf  # agent 2: an older garbage step only shortens its history
    bad = SceneObservation(h, obs.history_mask, obs.agent_mask, obs.ego, obs.lanes, obs.dt)
    out = p.predict(bad)
    out.mixture.validate()
    for t in (out.mixture.means, out.mixture.covs, out.mixture.probs):
        assert bool(torch.isfinite(t).all())
    assert out.fallback[0].tolist() == [False, True, False]
    assert bool(out.reason["non_finite"][0, 1])
    # agent 0 is unaffected by agent 1's NaN (it is only a masked neighbour now)
    clean = p.predict(obs)
    assert torch.isfinite(clean.mixture.means[0, 0]).all()

    # a garbage ego state does not poison the agents
    ego = obs.ego.clone()
    ego[0, 0] = math.inf
    out = p.predict(SceneObservation(obs.history, obs.history_mask, obs.agent_mask, ego, obs.lanes, obs.dt))
    out.mixture.validate()
    assert not bool(out.fallback.any()) and bool(torch.isfinite(out.mixture.means).all())


def test_survives_troubled_observation(build):
    """The registry's robustness contract (test_predictor_registry), for the learned predictor."""
    # history H = 4, shorter than the network's 10: padded as unobserved
    p = make_predictor("learned")
    for dtype in (torch.float32, torch.float64):
        obs = build.troubled_obs(dtype)
        out = p.predict(obs)
        m = out.mixture
        m.validate()
        assert m.means.dtype == dtype and tuple(m.means.shape) == (2, 5, 3, 25, 2)
        for t in (m.means, m.covs, m.probs):
            assert bool(torch.isfinite(t).all())
        assert not bool(out.fallback[:, 4].any())
        for k, v in out.reason.items():
            assert bool((v <= out.fallback).all()), k
        assert bool(out.fallback[0, 1] & out.fallback[0, 2] & out.fallback[1, 0] & out.fallback[1, 1])
        assert not bool(out.fallback[0, 0] | out.fallback[0, 3] | out.fallback[1, 2] | out.fallback[1, 3])


def test_nearest_others_order_and_padding():
    pos = torch.tensor([[0.0, 0.0]])
    others = torch.tensor([[[30.0, 0.0, 0, 1], [5.0, 4.0, 0, 2], [-10.0, 0.0, 0, 3]]])
    valid = torch.tensor([[True, True, False]])
    s, m = nearest_others(pos, others, valid, 4)
    assert m.tolist() == [[True, True, False, False]]
    assert s[0, :, 3].tolist() == [2.0, 1.0, 0.0, 0.0]


# --------------------------------------------------------------------------- planner


@pytest.mark.parametrize("name", ["glk", "learned"])
def test_plugs_into_planner_by_name(env_observations, name):
    from torchprobe.planner import Planner
    from torchprobe.synthetic import straight_reference

    p = make_predictor(name)
    state = p.init_state(1, 3)
    for o in env_observations:  # consecutive steps, so GLK's Bayes update runs
        out = p.predict(to_obs(o), state)
        state = out.state
    mix = out.mixture
    assert isinstance(mix, GaussianMixture)
    ego = EgoState(torch.as_tensor(env_observations[-1]["ego"], dtype=torch.float32))
    ref = straight_reference(ego.state, 25, 0.1, 6.0, 4.0)
    result = Planner(PlannerConfig(name="no_probing", iterations=5)).plan(ego, ref, mix)
    assert tuple(result.controls.shape) == (1, 25, 2)
    assert bool(torch.isfinite(result.controls).all()) and bool(torch.isfinite(result.states).all())
