"""Online belief update of the closed loop (DESIGN.md item 9), and what the ego
assumes each agent wants (the agent reference of the reward model).

Each control step, after the agents have moved, each particle φ_m of agent i
is weighted by the likelihood of the agent's observed position under the
previous step's prediction, its modes mixed by the Boltzmann likelihood of the
ego's executed motion:

    log ℓ_m = log Σ_k p̂_k(φ_m) N(x^i_obs; μ_k(1), C_k(1))

with μ_k(1), C_k(1) the first step of the previous prediction
(``means[:, :, :, 0]``, ``covs[:, :, :, 0]``) and p̂_k(φ_m) from
:mod:`torchprobe.behaviour` on the reward features of that prediction against
the ego's plan of the previous step, whose first step is what the ego executed
(the whole planned path is translated so that its first point is the ego's
observed position: the executed motion, plus what the ego meant to do next).
Then the weights are normalised in log space and the rows whose effective
sample size dropped below ``resample_threshold · M`` are resampled
systematically with a Gaussian jitter (``jitter_std``).

Three departures from that plain filter, each measured on the paper's scenes
(``BeliefConfig``; docs/scenarios.md):

- before the reweighting, the transition of a φ that may switch: with
  probability ``switch_rate`` a driver's φ is redrawn from the prior
  (:func:`torchprobe.belief.rejuvenate`). Jitter alone let a cloud narrowed to
  a std of 0.04 move 0.005 per step: B.2's switch went unseen;
- p̂_k(φ) mixes with a uniform p_k (``mode_prior``), not the prediction's:
  glk_speed's p_k follows the observed speed (0.96 on 'hold' while a driver
  holds), which makes p̂_k alike for every φ and the observation uninformative;
- the modes a driver could not take without running into the agent ahead of it
  get p_k = 0 (``leader_gap``, :mod:`.leaders`): braking for a leader is not
  yielding to the ego.

Particles are kept in ``phi_bounds``.

Opt-in instead (measured in docs/evaluation.md#the-drivers-own-model-as-the-belief):
``observation: driver`` scores the drivers with their own reward model
(:mod:`.driver_likelihood`) instead of the modes above, and ``prior: types``
holds a set of particles per driver type, the switch transition a Markov chain
over the type (:mod:`torchprobe.belief_types`).

Randomness comes from one ``torch.Generator`` per scene, consumed row by row,
so a scene's belief does not depend on which other scenes share its batch, as
long as the batch has as many agent slots (the draws are per slot: a batch
padded to more agents draws more numbers per row).

Shapes: B scenes, N agent slots, M particles, D = 3, K modes, T steps.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from ..behaviour import boltzmann_log_likelihood, reward_features
from ..belief import init_belief, rejuvenate, reweight, systematic_resample
from ..belief_types import init_type_belief, resample_within_types, switch_types
from ..config import BeliefConfig, ObjectiveConfig, UpdateModel
from ..observation import KEEP, SceneObservation
from ..predictors.lanes import interpolate_polyline, project_to_polyline, segments
from ..types import AgentReference, GaussianMixture, ParticleBelief
from .driver_likelihood import LaneSnapshot, driver_log_likelihood
from .leaders import leader_feasible_modes
from .update_inputs import UpdateInputs, update_inputs, update_log_likelihood

Tensor = torch.Tensor


def initial_belief(cfg: BeliefConfig, num_agents: int, generators: Sequence[torch.Generator],
                   dtype=torch.float32, device="cpu") -> ParticleBelief:
    """The prior belief of each scene (``cfg.prior``: N(φ̂, diag(std²)), or the types'
    mixture), one generator per scene (on ``device``; drawn in float64, then cast).
    Particles (B = len(generators), N, M, D)."""
    if cfg.prior == "types":
        means, probs = type_prior(cfg, device=device)
        rows = [init_type_belief(means, cfg.type_std, probs, 1, num_agents, cfg.num_particles, generator=g)
                for g in generators]
    else:
        mean, cov = prior_mean_cov(cfg, device=device)
        rows = [init_belief(mean, cov, 1, num_agents, cfg.num_particles, generator=g) for g in generators]
    particles = _bounded(torch.cat([r.particles for r in rows]), cfg)
    return ParticleBelief(particles=particles.to(device=device, dtype=dtype),
                          log_weights=torch.cat([r.log_weights for r in rows]).to(device=device, dtype=dtype))


def _bounded(particles: Tensor, cfg: BeliefConfig) -> Tensor:
    """Particles (..., D) clamped to ``cfg.phi_bounds``."""
    return particles.clamp(*cfg.phi_bounds)


def prior_mean_cov(cfg: BeliefConfig, dtype=torch.float64, device="cpu") -> tuple[Tensor, Tensor]:
    """The prior N(φ̂, diag(std²)): mean (D,), covariance (D, D)."""
    mean = torch.tensor(cfg.prior_mean, dtype=dtype, device=device)
    return mean, torch.diag(torch.tensor(cfg.prior_std, dtype=dtype, device=device) ** 2)


def type_prior(cfg: BeliefConfig, dtype=torch.float64, device="cpu") -> tuple[Tensor, Tensor]:
    """The types prior's means (C, D) and probabilities (C,)."""
    return (torch.tensor(cfg.type_means, dtype=dtype, device=device),
            torch.tensor(cfg.type_probs, dtype=dtype, device=device))


def update_mode_probs(prediction: GaussianMixture, cfg: BeliefConfig, vehicle_length: float,
                      vehicle_width: float) -> GaussianMixture:
    """The prediction with the p_k the update mixes p̂_k(φ) with: uniform over the
    modes with p_k > 0, or the predictor's (``cfg.mode_prior``), zero on the modes
    that run into the agent ahead (``cfg.leader_gap``; unless that leaves none),
    renormalised. Padding rows keep theirs."""
    probs = prediction.probs
    if cfg.mode_prior == "uniform":  # uniform over the modes the predictor offers (p_k > 0)
        probs = (probs > 0).to(probs.dtype)
    if cfg.leader_gap is not None:
        feasible = leader_feasible_modes(prediction, vehicle_length, vehicle_width, cfg.leader_gap)
        kept = probs * feasible.to(probs.dtype)
        # none of the offered modes feasible: all of them count (as when none is feasible at all)
        probs = torch.where(kept.sum(-1, keepdim=True) > 0, kept, probs)
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(torch.finfo(probs.dtype).tiny)
    probs = torch.where(prediction.mask[..., None], probs, prediction.probs)
    return dataclasses.replace(prediction, probs=probs)


def agent_reference(obs: SceneObservation, v_bar: Tensor | float, horizon: int, dt: float) -> AgentReference:
    """What the ego assumes each agent wants: speed v̄ and, as path, its current
    lane's centre line from its projection advanced at v̄.

    Args:
        obs: the observation (current states (B, N, 4), lanes' 'keep' centre lines).
        v_bar: [m/s] float or (B,) (the scene's v̄).
    Returns:
        AgentReference speed (B, N), path (B, N, T, 2). Agents without a usable
        lane (or padding) get their constant-velocity line at v̄ (finite).
    """
    cur = obs.current
    B, N, _ = cur.shape
    kw = dict(dtype=cur.dtype, device=cur.device)
    v = torch.as_tensor(v_bar, **kw).expand(B)[:, None].expand(B, N).contiguous()
    ok = obs.agent_mask & torch.isfinite(cur).all(-1)
    cur = torch.where(ok[..., None], cur, torch.zeros_like(cur))
    t = torch.arange(1, horizon + 1, **kw) * dt
    cl = obs.lanes.centerlines[:, :, KEEP].to(**kw)  # (B, N, P, 2)
    lane_ok = ok & obs.lanes.mask[:, :, KEEP] & torch.isfinite(cl).flatten(-2).all(-1)
    P = cl.shape[-2]
    dummy = torch.zeros(P, 2, **kw)
    dummy[:, 0] = torch.arange(P, **kw)
    cl = torch.where(lane_ok[..., None, None], cl, dummy)
    seg = segments(cl)
    s0 = project_to_polyline(cur[..., :2], cl, seg).s  # (B, N)
    lane_path, _ = interpolate_polyline(cl, s0[..., None] + v[..., None] * t, seg)  # (B, N, T, 2)
    th = cur[..., 2]
    heading = torch.stack([torch.cos(th), torch.sin(th)], -1)[:, :, None]  # (B, N, 1, 2)
    cv = cur[..., None, :2] + (v[..., None] * t)[..., None] * heading
    path = torch.where(lane_ok[..., None, None], lane_path, cv)
    return AgentReference(speed=v, path=path)


@dataclass
class DriverEvidence:
    """What observation "driver" scores: the road one step ago, as each agent saw
    it (:func:`~torchprobe.runner.driver_likelihood.lane_snapshot`), and the agents'
    speeds now, (B, N) [m/s]."""

    snapshot: LaneSnapshot
    speed_now: Tensor


@dataclass
class BeliefStep:
    """What one update did: log_likelihood (B, N, M) (zeros where not updated),
    updated (B, N) bool, resampled (B, N) bool, ess (B, N) after reweighting, and
    with ``update_belief(keep_inputs=True)`` the update's parts (None with
    observation "driver", which scores another model)."""

    log_likelihood: Tensor
    updated: Tensor
    resampled: Tensor
    ess: Tensor
    inputs: Optional[UpdateInputs] = None


def executed_ego_path(prev_plan_positions: Tensor, ego_now: Tensor) -> Tensor:
    """The previous plan's positions (B, T, 2) (t = 1..T, step 1 = now) translated so
    that step 1 is the ego's observed position ``ego_now (B, 2)``."""
    return prev_plan_positions + (ego_now - prev_plan_positions[:, 0])[:, None]


def intended_ego_path(ego: Tensor, prev_plan_positions: Optional[Tensor], horizon: int, dt: float) -> Tensor:
    """(B, T, 2) where the ego means to be at t = 1..T from now: the previous plan
    (``prev_plan_positions (B, T, 2)``) shifted by one step, translated to the ego's
    position ``ego (B, 4)``, its last step extrapolated; constant velocity along
    the heading when there is no previous plan (None)."""
    if prev_plan_positions is None:
        t = torch.arange(1, horizon + 1, dtype=ego.dtype, device=ego.device) * dt
        head = torch.stack([torch.cos(ego[:, 2]), torch.sin(ego[:, 2])], -1)
        return ego[:, None, :2] + (ego[:, 3, None] * t)[..., None] * head[:, None]
    path = executed_ego_path(prev_plan_positions, ego[:, :2])
    return torch.cat([path[:, 1:], 2 * path[:, -1:] - path[:, -2:-1]], dim=1)


def belief_observer(cfg: BeliefConfig, horizon: int, dt: float):
    """The belief's own observation model: a glk_speed predictor with
    ``cfg.observation_accelerations`` (uniform prior) when ``cfg.observation ==
    "speed_modes"``, else None (the planner's prediction is used)."""
    if cfg.observation != "speed_modes":
        return None
    from ..predictors import make_predictor

    acc = tuple(cfg.observation_accelerations)
    return make_predictor("glk_speed", horizon=horizon, dt=dt, num_modes=len(acc), accelerations=acc,
                          prior=(1.0,) * len(acc), speed_sigma=cfg.observation_speed_sigma)


def belief_log_likelihood(belief: ParticleBelief, prediction: GaussianMixture, agents: AgentReference,
                          ego_path: Tensor, observed: Tensor, objective: ObjectiveConfig,
                          mode_log_likelihood: Optional[Tensor] = None,
                          mode_mask: Optional[Tensor] = None, model: Optional[UpdateModel] = None,
                          inputs: Optional[UpdateInputs] = None) -> Tensor:
    """log Σ_k p̂_k(φ_m) N(observed; μ_k(1), C_k(1)) per particle, (B, N, M).

    Args:
        belief: particles (B, N, M, D).
        prediction: the previous step's mixture (B, N, K, T, ·), sanitized or not.
        agents: the agent reference used with that prediction.
        ego_path: (B, T, 2) the ego's executed / planned positions over that horizon.
        observed: (B, N, 2) the agents' observed positions now (finite where used).
        objective: rationality λ, distance cap and dt of the ego's agent model.
        mode_log_likelihood: (B, N, K) the predictor's own log-likelihood of the
            observation under each previous mode (see ``PredictorOutput``), used
            where ``mode_mask (B, N)`` holds instead of the position Gaussian.
        model: the update's own reward model (``BeliefConfig.update_model``; None:
            the objective's).
        inputs: :func:`update_inputs` of these arguments, if already computed.
    """
    if inputs is None:
        inputs = update_inputs(prediction, agents, ego_path, observed, objective.dt, mode_log_likelihood, mode_mask)
    lam, cap, scales = (model or UpdateModel()).resolve(objective.behaviour)
    return update_log_likelihood(inputs, belief.particles, lam, cap, scales)


def update_belief(belief: ParticleBelief, prediction: GaussianMixture, agents: AgentReference, ego_path: Tensor,
                  observed: Tensor, observed_mask: Tensor, cfg: BeliefConfig, objective: ObjectiveConfig,
                  generators: Sequence[torch.Generator], mode_log_likelihood: Optional[Tensor] = None,
                  mode_mask: Optional[Tensor] = None, vehicle_length: float = 5.0,
                  vehicle_width: float = 2.0, driver_evidence: Optional[DriverEvidence] = None,
                  keep_inputs: bool = False) -> tuple[ParticleBelief, BeliefStep]:
    """One filter step: the switch transition (``cfg.switch_rate``), reweight by the
    observation model (``cfg.observation``: :func:`driver_log_likelihood` on
    ``driver_evidence``, else :func:`belief_log_likelihood` on
    :func:`update_mode_probs`), then resampling with jitter below the ESS
    threshold (with prior "types", within each type), scene by scene with its own
    generator (``generators[b]`` for row b), and the particles kept in
    ``cfg.phi_bounds``.

    ``observed_mask (B, N)``: agents observed now that were also predicted at the
    last step; the others keep their belief unchanged. ``vehicle_length`` /
    ``vehicle_width`` [m]: the bodies' size, for the leader gap. ``keep_inputs``:
    return the update's parts in the BeliefStep (what ``torchprobe behaviour``
    records).
    """
    B, N, M, _ = belief.particles.shape
    mask = observed_mask & prediction.mask & torch.isfinite(observed).all(-1)
    driver = cfg.observation == "driver"
    if driver:
        if driver_evidence is None:
            raise ValueError("driver_evidence: observation 'driver' needs the last step's road and the speeds now")
        mask = mask & driver_evidence.snapshot.ok.to(mask.device) & torch.isfinite(driver_evidence.speed_now)
    belief = _transition(belief, cfg, generators, mask)
    inputs = None
    if driver:
        ll = driver_log_likelihood(driver_evidence.snapshot, belief.particles, agents.speed, driver_evidence.speed_now,
                                   cfg.driver, cfg.driver_rationality, cfg.observation_speed_sigma, objective.dt)
    else:
        prediction = update_mode_probs(prediction, cfg, vehicle_length, vehicle_width)
        inputs = update_inputs(prediction, agents, ego_path, observed, objective.dt, mode_log_likelihood, mode_mask)
        ll = belief_log_likelihood(belief, prediction, agents, ego_path, observed, objective, model=cfg.update_model,
                                   inputs=inputs)
    ll = torch.where(mask[..., None] & torch.isfinite(ll), ll.to(belief.log_weights.dtype), torch.zeros_like(ll))
    post = reweight(belief, ll, mask)
    ess = torch.exp(-torch.logsumexp(2.0 * post.log_weights, dim=-1))
    if cfg.prior == "types":
        parts, lws, res = [], [], []
        C = len(cfg.type_means)
        for i in range(B):
            row = ParticleBelief(post.particles[i:i + 1], post.log_weights[i:i + 1])
            new, did = resample_within_types(row, C, generator=generators[i], jitter_std=cfg.jitter_std,
                                             threshold=cfg.resample_threshold, mask=mask[i:i + 1])
            parts.append(new.particles)
            lws.append(new.log_weights)
            res.append(did)
        out = ParticleBelief(torch.cat(parts), torch.cat(lws)) if B else post
        resampled = torch.cat(res) if B else torch.zeros(0, N, dtype=torch.bool)
    else:  # every row at once, each drawing from its own generator
        out, resampled = systematic_resample(post, generator=list(generators[:B]), jitter_std=cfg.jitter_std,
                                             threshold=cfg.resample_threshold, mask=mask)
    out = ParticleBelief(_bounded(out.particles, cfg), out.log_weights)
    return out, BeliefStep(log_likelihood=ll, updated=mask, resampled=resampled, ess=ess,
                           inputs=inputs if keep_inputs else None)



def _transition(belief: ParticleBelief, cfg: BeliefConfig, generators: Sequence[torch.Generator],
                mask: Tensor) -> ParticleBelief:
    """The switch transition of the rows in ``mask (B, N)``, row by row with its generator."""
    B = belief.particles.shape[0]
    if not (cfg.switch_rate > 0 and B):
        return belief
    dtype, device = belief.particles.dtype, belief.particles.device
    types = cfg.prior == "types"
    a, b = type_prior(cfg, dtype, device) if types else prior_mean_cov(cfg, dtype, device)
    if not types:  # a = the prior's mean, b = its covariance; every row at once, each with its generator
        out = rejuvenate(belief, a, b, cfg.switch_rate, list(generators[:B]), mask)
        return ParticleBelief(_bounded(out.particles, cfg), out.log_weights)
    rows = []
    for i in range(B):  # a = the types' means, b = their probabilities
        row = ParticleBelief(belief.particles[i:i + 1], belief.log_weights[i:i + 1])
        rows.append(switch_types(row, a, cfg.type_std, b, cfg.switch_rate, generators[i], mask[i:i + 1]))
    return ParticleBelief(_bounded(torch.cat([r.particles for r in rows]), cfg), torch.cat([r.log_weights for r in rows]))


def belief_mode_probs(belief: ParticleBelief, prediction: GaussianMixture, agents: AgentReference,
                      ego_path: Tensor, objective: ObjectiveConfig) -> Tensor:
    """The belief's mode probabilities for the ego's planned motion, (B, N, K):

        p̃_k = Σ_m w_m p̂_k(φ_m),   p̂_k(φ) = p_k exp(λ R_k(φ)) / Σ_j p_j exp(λ R_j(φ))

    (the Boltzmann model of DESIGN.md item 7 averaged over the posterior), with
    ``ego_path (B, T, 2)`` the motion the ego intends (the previous plan, shifted).
    Why: the safety term weighs each mode by its probability; the predictor's
    own p_k only knows the agents' past, the belief also knows how this driver
    reacts to the ego (a defensive one's yielding mode gains probability when
    the ego noses in). Rows of padding agents keep the predictor's probabilities.
    """
    pred = prediction.sanitized()
    b = objective.behaviour
    feats = reward_features(pred.means, ego_path, agents.speed, agents.path, objective.dt, b.distance_cap)
    log_p_hat = boltzmann_log_likelihood(feats, belief.particles, pred.probs, b.rationality)  # (B, N, M, K)
    w = torch.softmax(belief.log_weights, dim=-1)[..., None]
    probs = (w * torch.exp(log_p_hat)).sum(-2)
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(torch.finfo(probs.dtype).tiny)
    return torch.where(pred.mask[..., None], probs, pred.probs)
