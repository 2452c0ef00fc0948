"""GLK, Gaussian Lane Keeping (Isele, Gupta, Liu, Bae, ITSC 2024), batched.

One mode per candidate lane (K = C = 3: keep, left, right). For mode c and
prediction time t, two Gaussians over the agent's position are fused by the
product of Gaussians (precision-weighted):

* constant velocity: mean ``p0 + v t (cos θ, sin θ)`` from the current state,
  covariance in the heading frame growing as ``σ0² + (g t)² + (½ a t²)²``
  (along and across track);
* lane snapping: the point of lane c's centre line at arc length ``s0 + v t``
  (s0 the agent's projection), offset laterally by ``d0 · max(0, 1 - t / τ)``
  (d0 the agent's current signed offset from that centre line, τ the transition
  time), so a 'left' mode moves over to the left lane's centre line in τ at a
  constant lateral speed; covariance tight across the lane and wider along it,
  growing as ``σ0² + (g t)²``, in the lane's local frame rotated by the centre
  line's heading at that arc length (so it follows curved lanes).

Early on the constant-velocity Gaussian is the tighter one along track; later
its covariance outgrows the lane's and the fused mean settles on the lane.

Mode probabilities: a prior (keep, left, right) renormalised over the lanes
that exist, then a recursive Bayes update each step: the posterior of the last
step times the likelihood of the newly observed position under each mode's
1-step-ahead Gaussian predicted at the last step (kept in the state), mixed
with a floor so that no existing mode dies for ever,
``p = floor + (1 - n·floor) · posterior`` (n existing modes), which keeps every
existing mode at or above ``floor`` exactly. Applied every step, this mix acts
like a small per-step chance of switching modes (a hidden Markov model): a mode
that keeps explaining the data worse settles a little above the floor, and one
that starts explaining it better takes over within a few steps.

The paper does not publish its growth schedules or the update's details; they
are configuration here (:class:`GLKConfig`) and the choices are explained there.

Shape letters: B scenes, N agents, K = 3 modes (= C candidate lanes), T steps,
H history steps, P polyline points.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..barrier import precision_2x2
from ..belief import gaussian_log_pdf_2d
from ..config import ConfigError
from ..observation import KEEP, LANE_NAMES, SceneObservation
from ..types import _Batch, _shape
from .base import (Predictor, PredictorConfig, PredictorOutput, check_history, frame_covariance, generic_fallback,
                   register_predictor)
from .constant_velocity import constant_velocity_gaussian, growing_variance
from .lanes import interpolate_polyline, project_to_polyline, segments, wrap_angle

Tensor = torch.Tensor

NUM_LANE_MODES = len(LANE_NAMES)


@dataclass(frozen=True)
class GLKConfig(PredictorConfig):
    """Gaussian Lane Keeping. Fields beyond :class:`PredictorConfig`:

    Mode probabilities:
        prior: (keep, left, right) prior probabilities, renormalised over the lanes
            that exist (each > 0).
        floor: lower bound on every existing mode's probability, in [0, 1/3).
        likelihood_sigma: [m] std of the isotropic 1-step-ahead Gaussian used in the
            Bayes update; None uses each mode's own fused covariance at one step.
            Why not None by default: that covariance starts at the planning σ0
            (~0.3 m), shared by all modes, which hides the few-cm differences
            between the modes' one-step motions that reveal a lane change; 0.1 m
            is the scale of one step's unmodelled motion at 10 Hz.
        relabel_fraction: a jump of the agent's offset from its 'keep' lane by more
            than this many lane widths between two steps means the scenario
            relabelled the candidates (the agent crossed into a neighbour lane):
            the probabilities restart from the prior.

    Constant-velocity Gaussian (heading frame), σ(t)² = σ0² + (g t)² + (½ a t²)²:
        cv_sigma0 [m], cv_growth_along / cv_growth_across [m/s],
        cv_accel_along / cv_accel_across [m/s²]: the acceleration terms make the
        straight-line guess lose out to the lane on curves within a second or two.

    Lane-snapping Gaussian (lane frame), σ(t)² = σ0² + (g t)²:
        lane_sigma0_along / lane_sigma0_across [m], lane_growth_along /
        lane_growth_across [m/s]: tight across the lane, wide along it (the lane
        says where, not when).
        transition_time: [s] time to move from the current lateral offset onto the
            lane's centre line (constant lateral speed). 2.5 s: highway-env's
            controlled vehicles change lanes in about 2 s, people in 3-5 s; at the
            paper's 2.5 s horizon a lane-change mode ends on the neighbour's centre.

    Lane matching:
        off_lane_factor: an agent farther than this many lane widths from every
            usable candidate's centre line is off-lane -> constant velocity.
        max_heading_offset: [rad] a lane whose tangent at the agent differs from the
            agent's heading by more than this is not followed by it (crossing or
            oncoming traffic) and gets no mode.
    """

    prior: tuple[float, float, float] = (0.8, 0.1, 0.1)
    floor: float = 0.02
    likelihood_sigma: Optional[float] = 0.1
    relabel_fraction: float = 0.5
    cv_sigma0: float = 0.5
    cv_growth_along: float = 1.0
    cv_growth_across: float = 0.5
    cv_accel_along: float = 1.0
    cv_accel_across: float = 2.0
    lane_sigma0_along: float = 1.0
    lane_sigma0_across: float = 0.3
    lane_growth_along: float = 1.0
    lane_growth_across: float = 0.2
    transition_time: float = 2.5
    off_lane_factor: float = 1.0
    max_heading_offset: float = math.pi / 2

    def check(self, path: str) -> None:
        super().check(path)
        if self.num_modes != NUM_LANE_MODES:
            raise ConfigError(f"{path}.num_modes: GLK has one mode per candidate lane "
                              f"({', '.join(LANE_NAMES)}): expected {NUM_LANE_MODES}, got {self.num_modes}")
        for i, p in enumerate(self.prior):
            if not p > 0:
                raise ConfigError(f"{path}.prior[{i}]: expected a probability > 0, got {p}")
        if not 0 <= self.floor < 1.0 / NUM_LANE_MODES:
            raise ConfigError(f"{path}.floor: expected a value in [0, 1/{NUM_LANE_MODES}), got {self.floor}")
        if self.likelihood_sigma is not None and not self.likelihood_sigma > 0:
            raise ConfigError(f"{path}.likelihood_sigma: expected a value > 0 or null, got {self.likelihood_sigma}")
        for name in ("relabel_fraction", "cv_sigma0", "lane_sigma0_along", "lane_sigma0_across",
                     "transition_time", "off_lane_factor"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")
        for name in ("cv_growth_along", "cv_growth_across", "cv_accel_along", "cv_accel_across",
                     "lane_growth_along", "lane_growth_across"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{path}.{name}: expected a value >= 0, got {getattr(self, name)}")
        if not 0 < self.max_heading_offset <= math.pi:
            raise ConfigError(f"{path}.max_heading_offset: expected a value in (0, π] rad, "
                              f"got {self.max_heading_offset}")


@dataclass(frozen=True)
class GLKState(_Batch):
    """GLK's per-agent memory between steps.

    Fields:
        probs: (B, N, K) mode probabilities after the last update (0 for missing lanes).
        known: (B, N) bool, ``probs`` hold a posterior (else the prior is used).
        modes: (B, N, K) bool, the modes that existed at the last update.
        step_mean: (B, N, K, 2) each mode's 1-step-ahead mean [m] predicted last step.
        step_cov: (B, N, K, 2, 2) and its covariance [m²] for the Bayes update.
        step_valid: (B, N, K) bool, a 1-step-ahead Gaussian was predicted.
        offset: (B, N) [m] signed offset from the 'keep' lane last step.
        offset_valid: (B, N) bool.
    """

    probs: Tensor
    known: Tensor
    modes: Tensor
    step_mean: Tensor
    step_cov: Tensor
    step_valid: Tensor
    offset: Tensor
    offset_valid: Tensor

    def check(self, batch_size: int, num_agents: int) -> "GLKState":
        want = (batch_size, num_agents, NUM_LANE_MODES)
        if tuple(self.probs.shape) != want:
            raise ValueError(f"state.probs: expected shape {want} (from the observation), "
                             f"got {_shape(self.probs)}; call init_state for this batch")
        return self


def fuse_gaussians(mean1: Tensor, cov1: Tensor, mean2: Tensor, cov2: Tensor) -> tuple[Tensor, Tensor]:
    """Product of two 2-D Gaussians (renormalised): precision-weighted fusion.

    C = (C1⁻¹ + C2⁻¹)⁻¹,  μ = C (C1⁻¹ μ1 + C2⁻¹ μ2).

    Args:
        mean1, mean2: (..., 2); cov1, cov2: (..., 2, 2) SPD; leading dims broadcast.
    Returns:
        mean (..., 2), cov (..., 2, 2) (exactly symmetric).
    """
    p1, p2 = precision_2x2(cov1), precision_2x2(cov2)
    cov = precision_2x2(p1 + p2)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    info = (p1 @ mean1[..., None] + p2 @ mean2[..., None])
    return (cov @ info)[..., 0], cov


def _sanitize_lanes(obs: SceneObservation, dtype, device):
    """Centre lines (B, N, C, P, 2), their ``segments``, widths (B, N, C) and usable
    (B, N, C): a lane is usable when it exists for a real agent and is finite, with
    a positive width and length. Non-finite lanes are replaced by a harmless
    straight line so that no NaN enters the geometry (unusable lanes' modes are
    masked afterwards)."""
    lanes = obs.lanes.to(device, dtype)
    cl, w = lanes.centerlines, lanes.widths
    fin = (torch.isfinite(cl) & (cl.abs() < 1e6)).flatten(-2).all(-1)
    P = cl.shape[-2]
    dummy = torch.zeros(P, 2, dtype=dtype, device=device)
    dummy[:, 0] = torch.arange(P, dtype=dtype, device=device)
    cl = torch.where(fin[..., None, None], cl, dummy)
    seg = segments(cl)
    usable = lanes.mask & obs.agent_mask[:, :, None] & fin & torch.isfinite(w) & (w > 0) & (seg.cum[..., -1] > 1e-6)
    w = torch.where(usable, w, torch.ones_like(w))
    return cl, seg, w, usable


@register_predictor("glk")
class GLKPredictor(Predictor):
    """Gaussian Lane Keeping over (keep, left, right) lanes; see the module docstring.

    Stateful (:class:`GLKState`): call ``predict`` once per observation step with the
    state it returned, so that each step's likelihood compares the newly observed
    position with the 1-step-ahead prediction made one step ``obs.dt`` before.
    ``state=None`` starts from the prior.

    Fallbacks: ``short_history``, ``stale``, ``non_finite``, ``invalid_output``
    (including outputs beyond ``max_mean_distance`` / ``max_sigma``) get
    ``fallback_prediction`` (GLK runs no external model: never ``model_error``);
    ``off_lane`` (farther than ``off_lane_factor`` widths from every usable lane)
    and ``no_lane`` (no usable lane) get GLK's own constant-velocity Gaussian
    on mode 0 with probability 1. A fallback agent's probabilities are kept in
    the state, not updated.
    """

    config_class = GLKConfig

    @property
    def num_modes(self) -> int:
        return NUM_LANE_MODES

    def init_state(self, batch_size: int, num_agents: int, device=None, dtype=torch.float32) -> GLKState:
        B, N, K = batch_size, num_agents, NUM_LANE_MODES
        z = dict(device=device, dtype=dtype)
        f = dict(device=device, dtype=torch.bool)
        return GLKState(probs=torch.zeros(B, N, K, **z), known=torch.zeros(B, N, **f),
                        modes=torch.zeros(B, N, K, **f), step_mean=torch.zeros(B, N, K, 2, **z),
                        step_cov=torch.eye(2, **z).expand(B, N, K, 2, 2).clone(),
                        step_valid=torch.zeros(B, N, K, **f), offset=torch.zeros(B, N, **z),
                        offset_valid=torch.zeros(B, N, **f))

    # ------------------------------------------------------------------ pieces

    def _cv(self, state: Tensor, times: Tensor) -> tuple[Tensor, Tensor]:
        c = self.config
        return constant_velocity_gaussian(state, times, c.cv_sigma0, c.cv_growth_along, c.cv_growth_across,
                                          c.cv_accel_along, c.cv_accel_across)

    def _lane(self, cl: Tensor, seg, s0: Tensor, d0: Tensor, speed: Tensor,
              times: Tensor) -> tuple[Tensor, Tensor]:
        """Lane-snapping Gaussians: cl (B, N, C, P, 2) and its ``segments``, s0/d0
        (B, N, C), speed (B, N), times (Tt,) -> means (B, N, C, Tt, 2), covs (B, N, C, Tt, 2, 2)."""
        c = self.config
        s = s0[..., None] + speed[:, :, None, None] * times  # arc length reached at the current speed
        pos, head = interpolate_polyline(cl, s, seg)
        ramp = (1.0 - times / c.transition_time).clamp(0.0, 1.0)
        d = d0[..., None] * ramp
        normal = torch.stack([-torch.sin(head), torch.cos(head)], -1)
        mean = pos + d[..., None] * normal
        var_a = growing_variance(times, c.lane_sigma0_along, c.lane_growth_along).expand_as(head)
        var_c = growing_variance(times, c.lane_sigma0_across, c.lane_growth_across).expand_as(head)
        return mean, frame_covariance(var_a, var_c, head)

    def _update(self, state: GLKState, modes: Tensor, prior: Tensor, pos: Tensor, offset: Tensor,
                width_keep: Tensor, update: Tensor) -> Tensor:
        """Recursive Bayes over modes; returns probs (B, N, K) (rows of non-``update``
        agents are meaningless)."""
        c = self.config
        relabel = (state.known & state.offset_valid & modes[..., KEEP]
                   & ((offset - state.offset).abs() > c.relabel_fraction * width_keep))
        old = modes & state.modes & (state.known & ~relabel)[..., None]
        new = modes & ~old
        ll = gaussian_log_pdf_2d(pos[:, :, None], state.step_mean, state.step_cov)  # (B, N, K)
        has_lik = update & old.any(-1) & (state.step_valid | ~old).all(-1)
        ll = torch.where(has_lik[..., None] & old, ll, torch.zeros_like(ll))
        tiny = torch.finfo(ll.dtype).tiny
        very_neg = torch.finfo(ll.dtype).min / 4
        logw = torch.where(old, torch.log(state.probs.clamp_min(tiny)) + ll, torch.full_like(ll, very_neg))
        q_old = torch.where(old, torch.softmax(logw, -1), torch.zeros_like(ll))
        mass_new = (prior * new).sum(-1, keepdim=True)
        # modes that appeared since the last step get their prior share; the others
        # split the rest by the posterior
        q = torch.where(new, prior, q_old * (1.0 - mass_new))
        n = modes.sum(-1, keepdim=True).to(q.dtype)
        return torch.where(modes, c.floor + (1.0 - n * c.floor) * q, torch.zeros_like(q))

    # ------------------------------------------------------------------ predict

    @property
    def mode_names(self) -> tuple[str, ...]:
        return ("keep lane", "left lane", "right lane")

    def predict(self, obs: SceneObservation, state: Optional[GLKState] = None) -> PredictorOutput:
        obs.validate(strict=False)
        c = self.config
        B, N = obs.agent_mask.shape
        K, T = NUM_LANE_MODES, self.horizon
        dev, dtp = obs.history.device, obs.history.dtype
        state = self.init_state(B, N, dev, dtp) if state is None else state.check(B, N).to(dev, dtp)
        real = obs.agent_mask

        hist = check_history(obs, c.min_history)
        x0 = hist.current  # zeros for agents that are not ok: the math stays finite
        pos0, th0, v0 = x0[..., :2], x0[..., 2], x0[..., 3]
        cl, seg, width, usable = _sanitize_lanes(obs, dtp, dev)

        proj = project_to_polyline(pos0[:, :, None, :], cl, seg)  # (B, N, C)
        aligned = wrap_angle(th0[..., None] - proj.heading).abs() <= c.max_heading_offset
        modes = usable & aligned & hist.ok[..., None]
        on_lane = modes & (proj.lateral.abs() <= c.off_lane_factor * width)
        no_lane = hist.ok & ~modes.any(-1)
        off_lane = hist.ok & modes.any(-1) & ~on_lane.any(-1)
        glk_ok = hist.ok & ~no_lane & ~off_lane
        modes = modes & glk_ok[..., None]

        # prediction times, plus one observation step ahead for the next update
        t = torch.arange(1, T + 1, device=dev, dtype=dtp) * c.dt
        times = torch.cat([t, torch.tensor([obs.dt], device=dev, dtype=dtp)])
        cv_mean, cv_cov = self._cv(x0, times)  # (B, N, T+1, 2)
        ls_mean, ls_cov = self._lane(cl, seg, proj.s, proj.lateral, v0, times)  # (B, N, C, T+1, 2)
        mean, cov = fuse_gaussians(cv_mean[:, :, None], cv_cov[:, :, None], ls_mean, ls_cov)
        m5 = modes[..., None, None]
        cv_mean_k = cv_mean[:, :, None].expand_as(mean)
        cv_cov_k = cv_cov[:, :, None].expand_as(cov)
        # a missing lane's mode holds the constant-velocity Gaussian (probability 0);
        # off-lane agents have no modes left: constant velocity on all, mode 0 certain
        mean = torch.where(m5, mean, cv_mean_k)
        cov = torch.where(m5[..., None], cov, cv_cov_k)

        prior = torch.tensor(c.prior, device=dev, dtype=dtp).expand(B, N, K) * modes
        prior = prior / prior.sum(-1, keepdim=True).clamp_min(torch.finfo(dtp).tiny)
        offset, w_keep = proj.lateral[..., KEEP], width[..., KEEP]
        probs = self._update(state, modes, prior, pos0, offset, w_keep, glk_ok)
        one_hot = torch.zeros_like(probs)
        one_hot[..., 0] = 1.0
        probs = torch.where(glk_ok[..., None], probs, one_hot)

        if c.likelihood_sigma is None:
            step_cov = cov[:, :, :, T]
        else:
            step_cov = (c.likelihood_sigma ** 2) * torch.eye(2, device=dev, dtype=dtp).expand(B, N, K, 2, 2)
        g3, g2 = glk_ok[..., None], glk_ok
        new_state = GLKState(
            probs=torch.where(g3, probs, state.probs),
            known=g2 | (state.known & real),
            modes=torch.where(g3, modes, state.modes),
            step_mean=torch.where(g3[..., None], mean[:, :, :, T], state.step_mean),
            step_cov=torch.where(g3[..., None, None], step_cov, state.step_cov),
            step_valid=modes & g3,
            offset=torch.where(g2, offset, state.offset),
            offset_valid=g2 & modes[..., KEEP],
        )
        reason = dict(hist.reason)
        reason["off_lane"] = off_lane
        reason["no_lane"] = no_lane
        generic = generic_fallback(reason)
        return self.finish(obs, mean[:, :, :, :T], cov[:, :, :, :T], probs, reason, new_state, substitute=generic)
