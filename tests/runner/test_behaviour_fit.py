"""The belief update's own reward model and its fit to recorded updates
(torchprobe/runner/update_inputs.py, behaviour_fit.py): the update against a
written-out per-particle formula, the fit recovering parameters from data its own
model generated, gradcheck, batch = row by row, the record's checks."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from torchprobe.behaviour import reward_features
from torchprobe.config import BeliefConfig, ConfigError, ObjectiveConfig, UpdateModel
from torchprobe.runner.behaviour_fit import (ModelParams, UpdateRecord, fit, mean_log_likelihood, record_updates,
                                             type_scores)
from torchprobe.runner.belief_update import update_belief
from torchprobe.runner.update_inputs import UpdateInputs, update_log_likelihood
from torchprobe.types import AgentReference, GaussianMixture, ParticleBelief

D64 = torch.float64
PLAIN = dict(resample_threshold=0.0, switch_rate=0.0, mode_prior="predictor", leader_gap=None)


def _scene():
    """One agent ahead of the ego in the next lane, three speed modes; three particles."""
    T = 25
    t = torch.arange(1, T + 1, dtype=D64) * 0.1
    modes = [torch.stack([10.0 + 6 * t + 0.5 * a * t * t, 4.0 + 0.1 * a * t], -1) for a in (-2.5, 0.0, 1.5)]
    means = torch.stack(modes)[None, None]
    covs = (0.3 * torch.eye(2, dtype=D64)).expand(1, 1, 3, T, 2, 2).clone()
    pred = GaussianMixture(means, covs, torch.tensor([[[0.25, 0.5, 0.25]]], dtype=D64),
                           torch.ones(1, 1, dtype=torch.bool))
    agents = AgentReference(speed=torch.tensor([[6.0]], dtype=D64), path=modes[1][None, None].clone())
    ego = torch.stack([14.0 + 6 * t, 4.0 - 2.0 * torch.exp(-t)], -1)[None]
    particles = torch.tensor([[[[0.3, 1.0, 0.2], [0.5, 0.0, 0.25], [0.4, 0.5, 0.2]]]], dtype=D64)
    return pred, agents, ego, ParticleBelief(particles, torch.log(torch.tensor([[[0.2, 0.5, 0.3]]], dtype=D64)))


def test_update_model_scores_with_its_own_parameters():
    """With an update model of its own, log ℓ_m = log Σ_k p_k e^{λ φᵀF_k} N_k / Σ_k p_k e^{λ φᵀF_k},
    F_k from the written-out features with that model's cap and scales."""
    pred, agents, ego, belief = _scene()
    obj = ObjectiveConfig()
    ll_modes = torch.tensor([[[0.0, -2.0, -5.0]]], dtype=D64)
    seen = torch.ones(1, 1, dtype=torch.bool)
    model = UpdateModel(rationality=0.7, distance_cap=9.0, feature_scales=(0.5, 1.0, 2.0))
    cfg = BeliefConfig(**PLAIN, update_model=model)
    _, step = update_belief(belief, pred, agents, ego, pred.means[:, :, 1, 0], seen, cfg, obj,
                            [torch.Generator().manual_seed(0)], ll_modes, seen, keep_inputs=True)
    f = reward_features(pred.means, ego, agents.speed, agents.path, obj.dt, 9.0)[0, 0]  # (K, D) at cap 9
    f = f * torch.tensor([0.5, 1.0, 2.0], dtype=D64)
    want = []
    for m in range(3):
        w = pred.probs[0, 0] * torch.exp(0.7 * (f * belief.particles[0, 0, m]).sum(-1))
        want.append(torch.log((w / w.sum() * ll_modes[0, 0].exp()).sum()))
    assert torch.allclose(step.log_likelihood[0, 0], torch.stack(want), atol=1e-10)
    # the recorded parts give the filter's likelihood back
    again = update_log_likelihood(step.inputs, belief.particles, 0.7, 9.0, (0.5, 1.0, 2.0))
    assert torch.allclose(again, step.log_likelihood, atol=1e-12)
    # unset fields are the planner's; the default model changes nothing
    _, plain = update_belief(belief, pred, agents, ego, pred.means[:, :, 1, 0], seen, BeliefConfig(**PLAIN), obj,
                             [torch.Generator().manual_seed(0)], ll_modes, seen)
    assert not torch.allclose(plain.log_likelihood, step.log_likelihood)
    assert UpdateModel().resolve(obj.behaviour) == (obj.behaviour.rationality, obj.behaviour.distance_cap,
                                                    (1.0, 1.0, 1.0))


def test_update_model_rejects_bad_values():
    with pytest.raises(ConfigError, match="rationality"):
        UpdateModel(rationality=0.0)
    with pytest.raises(ConfigError, match=r"feature_scales\[2\]"):
        UpdateModel(feature_scales=(1.0, 1.0, -1.0))
    with pytest.raises(ConfigError, match="update_model"):  # the drivers' model has nothing it would change
        BeliefConfig(observation="driver", prior="types", update_model=UpdateModel(rationality=0.5))


def _synthetic(S: int, theta: ModelParams, seed: int = 0, K: int = 4, T: int = 10) -> UpdateRecord:
    """Updates drawn from the model itself: random features and φ, the driver's mode drawn
    from p̂(φ; θ), its observed speed N(mode speed, σ) scored by every mode."""
    g = np.random.default_rng(seed)
    distances = g.uniform(0.0, 30.0, (S, K, T))
    speed = -g.uniform(0.0, 20.0, (S, K))
    lane = -g.uniform(0.0, 10.0, (S, K))
    log_probs = np.full((S, K), -math.log(K))
    phi = g.uniform(0.0, 1.0, (S, 3))
    inputs = UpdateInputs(*(torch.as_tensor(a)[:, None] for a in (distances, speed, lane, log_probs,
                                                                    np.zeros((S, K)))))
    f = inputs.features(theta.distance_cap, (theta.speed_scale, 1.0, theta.lane_scale))[:, 0]  # (S, K, 3)
    logits = torch.as_tensor(log_probs) + theta.rationality * (f * torch.as_tensor(phi)[:, None]).sum(-1)
    p = torch.softmax(logits, -1).numpy()
    k = (p.cumsum(-1) > g.uniform(size=(S, 1))).argmax(-1)
    mode_speed = np.linspace(-1.5, 1.5, K)
    sigma = 0.6
    obs = mode_speed[k] + sigma * g.standard_normal(S)
    log_obs = -0.5 * ((obs[:, None] - mode_speed) / sigma) ** 2 - math.log(sigma * math.sqrt(2 * math.pi))
    return UpdateRecord(distances=distances.astype(np.float32), speed=speed.astype(np.float32),
                        lane=lane.astype(np.float32), log_probs=log_probs.astype(np.float32),
                        log_obs=log_obs.astype(np.float32), phi=phi, defensive=phi[:, 1] > 0.425,
                        episode=np.arange(S) // 50, step=np.arange(S) % 50, agent=np.zeros(S, dtype=np.int64),
                        scene="synthetic", planner="none", dt=0.1).validate()


def test_fit_recovers_the_parameters_that_generated_the_data():
    truth = ModelParams(rationality=0.5, distance_cap=8.0, speed_scale=0.3, lane_scale=2.0)
    rec = _synthetic(20000, truth)
    start = ModelParams(rationality=0.2, distance_cap=20.0)
    result = fit(rec, start)
    got = result.params
    for name in ("rationality", "distance_cap", "speed_scale", "lane_scale"):
        assert getattr(got, name) == pytest.approx(getattr(truth, name), rel=0.15), name
    assert result.train_ll > result.start_train_ll
    assert result.train_ll >= mean_log_likelihood(rec, truth) - 1e-6  # the MLE beats the truth on its own data
    assert result.at_bound == ()
    # data that want a negative lane weight (the feature's sign flipped after drawing):
    # its scale ends at the lower bound, and the fit says so
    flipped = dataclasses.replace(rec, lane=-rec.lane)
    assert fit(flipped, start, bounds=(1e-2, 1e2)).at_bound == ("lane_scale",)
    # a parameter not freed stays where it started
    held = fit(rec, start, free=("rationality",)).params
    assert held.distance_cap == 20.0 and held.speed_scale == 1.0


def test_cli_lists_the_parameters_the_fit_frees():
    from torchprobe.behaviour_cli import _PARAMETERS  # a copy, so that --help imports no torch
    from torchprobe.runner.behaviour_fit import PARAMETERS

    assert _PARAMETERS == PARAMETERS


def test_fit_rejects_unknown_parameters():
    rec = _synthetic(200, ModelParams(0.5, 8.0))
    with pytest.raises(ValueError, match="free"):
        fit(rec, ModelParams(0.2, 20.0), free=("rationality", "lambda"))
    with pytest.raises(ValueError, match="distance_cap"):
        ModelParams(0.2, 0.0)


def test_likelihood_gradcheck_in_every_parameter():
    rec = _synthetic(30, ModelParams(0.5, 8.0), K=3, T=5)
    inputs, phi = rec.inputs()

    def f(lam, cap, s1, s3):
        return update_log_likelihood(inputs, phi, lam, cap, (s1, 1.0, s3))

    args = tuple(torch.tensor(v, dtype=D64, requires_grad=True) for v in (0.4, 7.0, 0.8, 1.3))
    assert torch.autograd.gradcheck(f, args)


def test_batched_likelihood_equals_row_by_row():
    rec = _synthetic(12, ModelParams(0.5, 8.0), K=3, T=6)
    inputs, _ = rec.inputs()
    particles = torch.rand(12, 1, 7, 3, dtype=D64, generator=torch.Generator().manual_seed(1))
    batch = update_log_likelihood(inputs, particles, 0.3, 11.0, (0.7, 1.0, 1.2))
    for i in range(12):
        one = UpdateInputs(*(getattr(inputs, k)[i:i + 1] for k in ("distances", "speed", "lane", "log_probs",
                                                                   "log_obs")))
        assert torch.allclose(batch[i:i + 1], update_log_likelihood(one, particles[i:i + 1], 0.3, 11.0,
                                                                     (0.7, 1.0, 1.2)), atol=1e-12)


def test_type_scores_sum_each_drivers_evidence():
    """Two drivers, two updates each: P(defensive) = sigmoid of the summed log-likelihood ratios."""
    K, T = 2, 1
    # mode 0 pays for distance, mode 1 does not; the observation says mode 0 (a yield)
    distances = np.array([[[10.0], [0.0]]] * 4, dtype=np.float32)
    log_obs = np.array([[0.0, -3.0], [0.0, -3.0], [-3.0, 0.0], [-3.0, 0.0]], dtype=np.float32)
    rec = UpdateRecord(distances=distances, speed=np.zeros((4, K), np.float32), lane=np.zeros((4, K), np.float32),
                       log_probs=np.full((4, K), math.log(0.5), np.float32), log_obs=log_obs,
                       phi=np.zeros((4, 3)), defensive=np.array([True, True, False, False]),
                       episode=np.array([0, 0, 1, 1]), step=np.array([1, 2, 1, 2]), agent=np.zeros(4, np.int64))
    params = ModelParams(1.0, 1e6)  # d_max far above 10 m: d_sat(d) = d
    types = ((0.0, 0.0, 0.0), (0.0, 0.1, 0.0))  # aggressive: indifferent; defensive: likes distance
    out = type_scores(rec, params, types)

    def llr(obs):  # log ℓ(defensive) - log ℓ(aggressive) for one update, written out
        pd = np.exp([1.0, 0.0]) / np.exp([1.0, 0.0]).sum()
        return math.log((pd * np.exp(obs)).sum()) - math.log((0.5 * np.exp(obs)).sum())

    p = [1 / (1 + math.exp(-2 * llr(log_obs[0]))), 1 / (1 + math.exp(-2 * llr(log_obs[2])))]
    assert out["drivers"] == 2 and out["classified"] == 100.0
    assert out["brier"] == pytest.approx(((p[0] - 1) ** 2 + p[1] ** 2) / 2, rel=1e-5)


def test_record_checks_and_round_trip(tmp_path):
    rec = _synthetic(120, ModelParams(0.5, 8.0), K=3, T=4)
    path = tmp_path / "updates.npz"
    rec.save(path)
    back = UpdateRecord.load(path)
    assert np.array_equal(back.distances, rec.distances) and back.scene == "synthetic"
    train, held = back.split(0.3)
    assert len(train) + len(held) == len(rec) and not set(train.episode) & set(held.episode)
    bad = rec.take(np.arange(120))
    bad.log_obs[3, 1] = np.nan
    with pytest.raises(ValueError, match="log_obs"):
        bad.validate()
    bad = rec.take(np.arange(120))
    bad.log_probs[5] = -np.inf
    with pytest.raises(ValueError, match="log_probs"):
        bad.validate()
    with pytest.raises(ValueError, match="phi"):
        UpdateRecord(**{**{k: getattr(rec, k) for k in ("distances", "speed", "lane", "log_probs", "log_obs",
                                                         "defensive", "episode", "step", "agent")},
                        "phi": rec.phi[:, :2]}).validate()
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not an update recording"):
        UpdateRecord.load(tmp_path / "other.npz")
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(ValueError, match="not a readable .npz"):
        UpdateRecord.load(tmp_path / "text.npz")
    with pytest.raises(ValueError, match="val_fraction"):
        rec.split(1.0)


@pytest.mark.slow
def test_closed_loop_records_what_the_filter_scored(tmp_path):
    """Two Monte Carlo episodes: one row per updated driver and step, its true φ the env's,
    and the recorded parts score the observer's five modes; then the CLI fits them."""
    from torchprobe.cli import main
    from torchprobe.config import PlannerConfig
    from torchprobe.envs import make_env

    rec = record_updates("MC", PlannerConfig(name="no_probing", guesses=("warm", "coast")), [3, 4], max_steps=12)
    assert rec.distances.shape[1:] == (5, 25) and set(rec.episode) == {3, 4}
    for seed in (3, 4):
        env = make_env("MC")
        _, info = env.reset(seed=seed)
        rows = rec.episode == seed
        np.testing.assert_allclose(rec.phi[rows], np.asarray(info["agent_phi"])[rec.agent[rows]])
        assert set(rec.step[rows]) == set(range(1, 13))  # after every step, the last one too; every driver
        assert rows.sum() == 12 * env.unwrapped.scene.num_agents
        env.close()
    assert math.isfinite(mean_log_likelihood(rec, ModelParams.of(ObjectiveConfig().behaviour)))
    path = tmp_path / "rec.npz"
    rec.save(path)
    assert main(["behaviour", "fit", "--data", str(path), "--free", "rationality", "--val-fraction", "0.5",
                 "--out", str(tmp_path / "fit.json")]) == 0
    import json

    out = json.loads((tmp_path / "fit.json").read_text())
    assert out["models"][1]["train_ll"] >= out["models"][0]["train_ll"] - 1e-9
    assert out["set"][0].startswith("loop.belief.update_model.rationality=")
