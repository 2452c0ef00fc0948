"""The belief's use of a predictor's mode likelihoods, and the belief-weighted mode
probabilities the planner gets; checked against direct per-particle computations."""
import math

import pytest
import torch

from torchprobe.behaviour import reward_features
from torchprobe.config import BeliefConfig, ObjectiveConfig
from torchprobe.runner.belief_update import belief_mode_probs, update_belief
from torchprobe.runner.config import LoopConfig
from torchprobe.types import AgentReference, GaussianMixture, ParticleBelief

D64 = torch.float64


def _scene():
    """One agent ahead of the ego in the next lane, three speed modes (yield, hold, close up)."""
    T = 25
    t = torch.arange(1, T + 1, dtype=D64) * 0.1
    modes = [torch.stack([10.0 + 6 * t + 0.5 * a * t * t, torch.full_like(t, 4.0)], -1) for a in (-2.5, 0.0, 1.5)]
    means = torch.stack(modes)[None, None]
    covs = (0.3 * torch.eye(2, dtype=D64)).expand(1, 1, 3, T, 2, 2).clone()
    probs = torch.tensor([[[0.25, 0.5, 0.25]]], dtype=D64)
    pred = GaussianMixture(means, covs, probs, torch.ones(1, 1, dtype=torch.bool))
    agents = AgentReference(speed=torch.tensor([[6.0]], dtype=D64), path=modes[1][None, None].clone())
    ego = torch.stack([14.0 + 6 * t, 4.0 - 2.0 * torch.exp(-t)], -1)[None]  # noses in just ahead of it
    particles = torch.tensor([[[[0.3, 1.0, 0.2], [0.5, 0.0, 0.25], [0.4, 0.5, 0.2]]]], dtype=D64)
    lw = torch.log(torch.tensor([[[0.2, 0.5, 0.3]]], dtype=D64))
    return pred, agents, ego, ParticleBelief(particles, lw)


def _p_hat(pred, agents, ego, phi, obj, probs=None):
    """Boltzmann mode probabilities of one particle, written out (no log-softmax helper)."""
    b = obj.behaviour
    f = reward_features(pred.means, ego, agents.speed, agents.path, obj.dt, b.distance_cap)[0, 0]  # (K, D)
    r = (f * phi).sum(-1)
    w = (pred.probs[0, 0] if probs is None else probs) * torch.exp(b.rationality * r)
    return w / w.sum()


#: the paper's plain update: the predictor's p_k, φ constant, every mode counts
PLAIN = dict(resample_threshold=0.0, switch_rate=0.0, mode_prior="predictor", leader_gap=None)


def test_belief_mode_probs_is_the_weighted_boltzmann_mixture():
    pred, agents, ego, belief = _scene()
    obj = ObjectiveConfig()
    got = belief_mode_probs(belief, pred, agents, ego, obj)[0, 0]
    w = belief.log_weights.exp()[0, 0]
    want = sum(w[m] * _p_hat(pred, agents, ego, belief.particles[0, 0, m], obj) for m in range(3))
    assert torch.allclose(got, want, atol=1e-10)
    # the safety-minded particle puts more mass on yielding than the indifferent one
    assert _p_hat(pred, agents, ego, belief.particles[0, 0, 0], obj)[0] > \
        _p_hat(pred, agents, ego, belief.particles[0, 0, 1], obj)[0]


def test_mode_likelihoods_replace_the_position_likelihood():
    pred, agents, ego, belief = _scene()
    obj = ObjectiveConfig()
    ll_modes = torch.tensor([[[0.0, -30.0, -60.0]]], dtype=D64)  # the agent visibly yielded
    g = [torch.Generator().manual_seed(0)]
    cfg = BeliefConfig(**PLAIN)
    seen = torch.ones(1, 1, dtype=torch.bool)
    observed = pred.means[:, :, 1, 0]  # its position says nothing: the modes differ by ~1 cm at one step
    new, step = update_belief(belief, pred, agents, ego, observed, seen, cfg, obj, g, ll_modes, seen)
    # per particle: log Σ_k p̂_k(φ_m) exp(ll_k), then normalised with the prior weights
    want = torch.stack([torch.log((_p_hat(pred, agents, ego, belief.particles[0, 0, m], obj)
                                   * ll_modes[0, 0].exp()).sum()) for m in range(3)])
    assert torch.allclose(step.log_likelihood[0, 0], want, atol=1e-9)
    post = torch.softmax(belief.log_weights[0, 0] + want, -1)
    assert torch.allclose(new.log_weights.exp()[0, 0], post, atol=1e-9)
    assert post[0] / post[1] > belief.log_weights.exp()[0, 0, 0] / belief.log_weights.exp()[0, 0, 1]
    # masked out: the position Gaussian is used instead
    _, step2 = update_belief(belief, pred, agents, ego, observed, seen, cfg, obj, g, ll_modes,
                             torch.zeros(1, 1, dtype=torch.bool))
    _, step3 = update_belief(belief, pred, agents, ego, observed, seen, cfg, obj, g)
    assert torch.allclose(step2.log_likelihood, step3.log_likelihood)
    assert math.isfinite(float(step2.log_likelihood.sum()))


def test_default_update_mixes_with_uniform_mode_probabilities():
    """The predictor's p_k (here 0.25 / 0.5 / 0.25) is replaced by 1/K inside p̂_k(φ)."""
    pred, agents, ego, belief = _scene()
    obj = ObjectiveConfig()
    ll_modes = torch.tensor([[[0.0, -3.0, -6.0]]], dtype=D64)
    seen = torch.ones(1, 1, dtype=torch.bool)
    cfg = BeliefConfig(**dict(PLAIN, mode_prior="uniform"))
    _, step = update_belief(belief, pred, agents, ego, pred.means[:, :, 1, 0], seen, cfg, obj,
                            [torch.Generator().manual_seed(0)], ll_modes, seen)
    uniform = torch.full((3,), 1 / 3, dtype=D64)
    want = torch.stack([torch.log((_p_hat(pred, agents, ego, belief.particles[0, 0, m], obj, uniform)
                                   * ll_modes[0, 0].exp()).sum()) for m in range(3)])
    assert torch.allclose(step.log_likelihood[0, 0], want, atol=1e-9)


def test_uniform_mode_prior_only_over_the_modes_offered():
    """A mode the predictor gives p_k = 0 (e.g. GLK's missing lane) stays out under the
    uniform prior: p_k = (1/2, 0, 1/2), not 1/3 each."""
    from torchprobe.runner.belief_update import update_mode_probs
    pred, _, _, _ = _scene()
    pred = GaussianMixture(pred.means, pred.covs, torch.tensor([[[0.7, 0.0, 0.3]]], dtype=D64), pred.mask)
    got = update_mode_probs(pred, BeliefConfig(**dict(PLAIN, mode_prior="uniform")), 5.0, 2.0).probs
    assert torch.allclose(got, torch.tensor([[[0.5, 0.0, 0.5]]], dtype=D64))


def test_modes_that_run_into_the_leader_are_left_out():
    """A second agent 9 m ahead of the first at 4 m/s: the first's hold and close-up
    modes (6 m/s) would leave under 2 m, so only yielding counts: p_k = (1, 0, 0)."""
    pred, agents, ego, belief = _scene()
    T = pred.means.shape[-2]
    t = torch.arange(1, T + 1, dtype=D64) * 0.1
    lead = torch.stack([19.0 + 4 * t, torch.full_like(t, 4.0)], -1)
    means = torch.cat([pred.means, lead.expand(1, 1, 3, T, 2)], dim=1)
    pred2 = GaussianMixture(means, pred.covs.expand(1, 2, 3, T, 2, 2).clone(), pred.probs.expand(1, 2, 3).clone(),
                            torch.ones(1, 2, dtype=torch.bool))
    agents2 = AgentReference(speed=agents.speed.expand(1, 2).clone(), path=torch.cat([agents.path, lead[None, None]], 1))
    b2 = ParticleBelief(belief.particles.expand(1, 2, 3, 3).clone(), belief.log_weights.expand(1, 2, 3).clone())
    ll_modes = torch.tensor([[[-1.0, -2.0, -3.0], [0.0, 0.0, 0.0]]], dtype=D64)
    seen = torch.ones(1, 2, dtype=torch.bool)
    cfg = BeliefConfig(**dict(PLAIN, leader_gap=2.0))
    _, step = update_belief(b2, pred2, agents2, ego, means[:, :, 1, 0], seen, cfg, ObjectiveConfig(),
                            [torch.Generator().manual_seed(0)], ll_modes, seen)
    # one feasible mode: p̂ = (1, 0, 0) for every φ, so every particle gets exp(ll_0)
    assert torch.allclose(step.log_likelihood[0, 0], torch.full((3,), -1.0, dtype=D64), atol=1e-9)
    # the leader has nobody ahead: its update is the plain one
    _, plain = update_belief(b2, pred2, agents2, ego, means[:, :, 1, 0], seen, BeliefConfig(**PLAIN),
                             ObjectiveConfig(), [torch.Generator().manual_seed(0)], ll_modes, seen)
    assert torch.allclose(step.log_likelihood[0, 1], plain.log_likelihood[0, 1], atol=1e-12)
    assert not torch.allclose(step.log_likelihood[0, 0], plain.log_likelihood[0, 0])


def test_switch_transition_batched_equals_row_by_row():
    """switch_rate > 0 draws from each scene's own generator: a batch of two scenes
    gives each row what it gets alone."""
    pred, agents, ego, belief = _scene()
    two = lambda x: torch.cat([x, x])  # noqa: E731
    pred2 = GaussianMixture(two(pred.means), two(pred.covs), two(pred.probs), two(pred.mask))
    agents2 = AgentReference(two(agents.speed), two(agents.path))
    b2 = ParticleBelief(two(belief.particles), two(belief.log_weights))
    ll = torch.tensor([[[0.0, -3.0, -6.0]]], dtype=D64)
    seen = torch.ones(1, 1, dtype=torch.bool)
    cfg = BeliefConfig(switch_rate=0.4, resample_threshold=1.0)
    obs = pred.means[:, :, 1, 0]
    both, _ = update_belief(b2, pred2, agents2, two(ego), two(obs), two(seen), cfg, ObjectiveConfig(),
                            [torch.Generator().manual_seed(3), torch.Generator().manual_seed(4)], two(ll), two(seen))
    for row, seed in ((0, 3), (1, 4)):
        alone, _ = update_belief(belief, pred, agents, ego, obs, seen, cfg, ObjectiveConfig(),
                                 [torch.Generator().manual_seed(seed)], ll, seen)
        assert torch.equal(both.particles[row], alone.particles[0])
        assert torch.equal(both.log_weights[row], alone.log_weights[0])
    assert not torch.equal(both.particles[0], both.particles[1])
    lo, hi = cfg.phi_bounds
    assert bool(((both.particles >= lo) & (both.particles <= hi)).all())


def test_next_belief_update_uses_the_predictors_probabilities(monkeypatch):
    """The planner gets belief-weighted mode probabilities; the belief's own next update
    must see the predictor's (else the belief enters its own update twice)."""
    import torchprobe.runner.closed_loop as cl
    import torchprobe.runner.pipeline as pipeline  # the loop's predict -> belief -> plan
    from torchprobe.config import PlannerConfig

    seen = {}

    def uniform(belief, prediction, agents, ego_path, objective):
        seen["predictor_probs"] = prediction.probs.clone()
        return torch.full_like(prediction.probs, 1.0 / prediction.probs.shape[-1])

    monkeypatch.setattr(pipeline, "belief_mode_probs", uniform)
    loop = cl.ClosedLoop("A.1", PlannerConfig(name="probing", iterations=2, guesses=("coast",)),
                         LoopConfig(predictor="glk", belief=BeliefConfig(num_particles=16), prefill_history=False,
                                    settle_time=None), record=False)
    loop.reset([0], max_steps=2)
    loop.step()
    assert torch.equal(loop.rows.prev_pred.probs, seen["predictor_probs"])
    assert not torch.allclose(loop.rows.prev_pred.probs, torch.full_like(loop.rows.prev_pred.probs, 1 / 3))
    for ep in loop.episodes:
        ep.env.close()


@pytest.mark.parametrize("observation,K", [("speed_modes", 5), ("prediction", 3)])
def test_closed_loop_belief_sees_its_own_observation_model(monkeypatch, observation, K):
    """observation: speed_modes gives the belief update the five-mode observer's previous
    prediction and likelihoods; "prediction" the planner's (glk_speed, three modes)."""
    import torchprobe.runner.closed_loop as cl
    import torchprobe.runner.pipeline as pipeline  # the loop's predict -> belief -> plan
    from torchprobe.config import PlannerConfig

    got = []
    real = pipeline.update_belief

    def spy(belief, prediction, *args, **kw):
        mode_ll = args[7]  # (agents, path, observed, seen, cfg, objective, generators, mode_ll, mask)
        got.append((prediction.probs.shape[-1], mode_ll.shape[-1]))
        return real(belief, prediction, *args, **kw)

    monkeypatch.setattr(pipeline, "update_belief", spy)
    loop = cl.ClosedLoop("B.1", PlannerConfig(name="probing", iterations=2, guesses=("coast",)),
                         LoopConfig(belief=BeliefConfig(num_particles=16, observation=observation),
                                    prefill_history=False, settle_time=None), record=False)
    loop.reset([0], max_steps=3)
    for _ in range(3):
        loop.step()
    assert got and all(k == K and k_ll == K for k, k_ll in got)
    assert loop.rows.prev_pred.probs.shape[-1] == 3  # the planner's prediction is unchanged
    for ep in loop.episodes:
        ep.env.close()
