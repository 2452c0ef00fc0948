"""Adapter for any model in the UniTraj / Wayformer / MTR output convention.

The model is any callable (an ``nn.Module`` included)

    model(obs: SceneObservation) -> (traj (B, N, K, T, 5), logits (B, N, K))

with ``traj[..., :] = (μx, μy, log σx, log σy, ρ)`` per mode and step, in each
agent's own frame (origin at its current position, x along its current
heading) unless ``frame="world"``. The adapter converts that to the planner's
Gaussian mixture: means ``origin + R μ``, covariances

    C = R diag(σ) [[1, ρ], [ρ, 1]] diag(σ) Rᵀ + jitter·I,

with log σ clamped to ``[log_sigma_min, log_sigma_max]`` and ρ to
``[-rho_limit, rho_limit]`` as those codebases do in their loss (MTR's
``nll_loss_gmm_direct``: ``log_std_range=(-1.609, 5.0)``, ``rho_limit=0.5``;
UniTraj's Wayformer copies it), and ``probs = softmax(logits)``.

Shape letters: B scenes, N agents, K modes, T steps.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, Literal, Optional

import torch

from ..config import ConfigError
from ..observation import SceneObservation
from ..types import GaussianMixture, _shape
from .base import Predictor, PredictorConfig, PredictorOutput, check_history, register_predictor, rotation

Tensor = torch.Tensor
logger = logging.getLogger(__name__)

#: log σ bounds of MTR / UniTraj's GMM loss: σ in [0.2 m, 148 m].
LOG_SIGMA_MIN = math.log(0.2)
LOG_SIGMA_MAX = 5.0
#: |ρ| bound of the same loss: keeps every covariance well conditioned (det ≥ 0.75 σx²σy²).
RHO_LIMIT = 0.5
#: [m²] added to the diagonal so that float32 rounding can never break positive definiteness.
JITTER = 1e-6


def trajectories_to_mixture(traj5: Tensor, logits: Tensor, origin: Tensor, heading: Tensor,
                            frame: str = "agent", mask: Optional[Tensor] = None,
                            log_sigma_min: float = LOG_SIGMA_MIN, log_sigma_max: float = LOG_SIGMA_MAX,
                            rho_limit: float = RHO_LIMIT, jitter: float = JITTER) -> GaussianMixture:
    """Convert ``(μx, μy, log σx, log σy, ρ)`` trajectories and mode logits to a world-frame mixture.

    Pure and differentiable (clamps pass no gradient outside their range).

    Args:
        traj5: (B, N, K, T, 5) per-mode trajectories.
        logits: (B, N, K) mode logits (-inf allowed for a disabled mode).
        origin: (B, N, 2) each agent's current position [m] (used when frame="agent").
        heading: (B, N) each agent's current heading [rad] (used when frame="agent").
        frame: "agent" (local frame of each agent) or "world" (already world frame).
        mask: (B, N) bool real agents (default all).
    Returns:
        GaussianMixture with means (B, N, K, T, 2), covs (B, N, K, T, 2, 2).
    """
    if frame not in ("agent", "world"):
        raise ValueError(f"frame: expected 'agent' or 'world', got {frame!r}")
    if traj5.dim() != 5 or traj5.shape[-1] != 5:
        raise ValueError(f"traj5: expected shape (B, N, K, T, 5), got {_shape(traj5)}")
    B, N, K, T, _ = traj5.shape
    if tuple(logits.shape) != (B, N, K):
        raise ValueError(f"logits: expected shape {(B, N, K)}, got {_shape(logits)}")
    mu = traj5[..., :2]
    sx = traj5[..., 2].clamp(log_sigma_min, log_sigma_max).exp()
    sy = traj5[..., 3].clamp(log_sigma_min, log_sigma_max).exp()
    rho = traj5[..., 4].clamp(-rho_limit, rho_limit)
    cxy = rho * sx * sy
    local = torch.stack([torch.stack([sx * sx + jitter, cxy], -1), torch.stack([cxy, sy * sy + jitter], -1)], -2)
    if frame == "agent":
        R = rotation(heading)[:, :, None, None]  # (B, N, 1, 1, 2, 2)
        means = origin[:, :, None, None, :] + (R @ mu[..., None])[..., 0]
        covs = R @ local @ R.transpose(-1, -2)
        covs = 0.5 * (covs + covs.transpose(-1, -2))
    else:
        means, covs = mu, local
    probs = torch.softmax(logits, dim=-1)
    if mask is None:
        mask = torch.ones(B, N, dtype=torch.bool, device=traj5.device)
    return GaussianMixture(means=means, covs=covs, probs=probs, mask=mask)


@dataclass(frozen=True)
class ExternalConfig(PredictorConfig):
    """Adapter settings. ``horizon`` (T) and ``num_modes`` (K) must match the model's output."""

    frame: Literal["agent", "world"] = "agent"  # frame of the model's (μx, μy, σ, ρ)
    log_sigma_min: float = LOG_SIGMA_MIN  # [log m] lower clamp of log σ (σ ≥ 0.2 m)
    log_sigma_max: float = LOG_SIGMA_MAX  # [log m] upper clamp of log σ (σ ≤ 148 m)
    rho_limit: float = RHO_LIMIT  # clamp of the correlation ρ to [-rho_limit, rho_limit]
    jitter: float = JITTER  # [m²] added to the covariance diagonal
    no_grad: bool = True  # run the model under torch.no_grad() (planning does not train it)
    sanitize_inputs: bool = True  # the model sees NaN/Inf history entries as 0 with history_mask False

    def check(self, path: str) -> None:
        super().check(path)
        if not self.log_sigma_min < self.log_sigma_max:
            raise ConfigError(f"{path}.log_sigma_min: expected < log_sigma_max ({self.log_sigma_max}), "
                              f"got {self.log_sigma_min}")
        if not 0 <= self.rho_limit < 1:
            raise ConfigError(f"{path}.rho_limit: expected a value in [0, 1), got {self.rho_limit}")
        if not self.jitter >= 0:
            raise ConfigError(f"{path}.jitter: expected a value >= 0, got {self.jitter}")


def sanitize_observation(obs: SceneObservation) -> SceneObservation:
    """A copy in which non-finite history entries are 0 and unobserved (so that one
    agent's NaN cannot reach the others through a model's attention)."""
    fin = torch.isfinite(obs.history).all(-1)
    hist = torch.where(fin[..., None], obs.history, torch.zeros_like(obs.history))
    lanes = obs.lanes
    lfin = torch.isfinite(lanes.centerlines).flatten(-2).all(-1) & torch.isfinite(lanes.widths)
    lanes = type(lanes)(centerlines=torch.where(lfin[..., None, None], lanes.centerlines,
                                                torch.zeros_like(lanes.centerlines)),
                        widths=torch.where(lfin, lanes.widths, torch.ones_like(lanes.widths)),
                        mask=lanes.mask & lfin)
    return SceneObservation(history=hist, history_mask=obs.history_mask & fin, agent_mask=obs.agent_mask,
                            ego=torch.nan_to_num(obs.ego), lanes=lanes, dt=obs.dt)


@register_predictor("external")
class ExternalModelAdapter(Predictor):
    """Wrap ``model(obs) -> (traj (B, N, K, T, 5), logits (B, N, K))`` as a predictor.

    ``make_predictor("external", model=net, horizon=25, num_modes=6)``. Stateless.
    Fallback (``fallback_prediction``) for ``short_history``, ``stale``,
    ``non_finite`` (input), ``invalid_output`` (NaN/+Inf anywhere in the agent's
    model output, all its logits -inf, or the converted mixture beyond the
    config's ``max_mean_distance`` / ``max_sigma``) and ``model_error``: the model
    raised an exception (any ``Exception``), so every real agent of the batch
    (the model is called once per batch) gets the fallback. The first such error
    is logged (warning, with its type, message and traceback) once per adapter;
    later ones are only counted in :attr:`model_errors`. A model output of the
    wrong type or shape is a programming error and raises ``ValueError``.
    """

    config_class = ExternalConfig

    def __init__(self, model: Callable[[SceneObservation], Any], config=None, **overrides):
        super().__init__(config, **overrides)
        if not callable(model):
            raise ConfigError(f"{self.name}.model: expected a callable or nn.Module, got {type(model).__name__}")
        self.model = model
        #: how many calls of the model raised (each became a ``model_error`` fallback)
        self.model_errors = 0

    def _run(self, obs: SceneObservation) -> Optional[tuple[Tensor, Tensor]]:
        """The model's (traj, logits) on obs's device and dtype; None if it raised."""
        c = self.config
        x = sanitize_observation(obs) if c.sanitize_inputs else obs
        try:
            if c.no_grad:
                with torch.no_grad():
                    out = self.model(x)
            else:
                out = self.model(x)
        except Exception as e:  # the user's model failing is a bad value for this step, not a crash
            self.model_errors += 1
            if self.model_errors == 1:
                logger.warning("%s: the model raised %s: %s; all agents of the batch get the fallback "
                               "(reason model_error); later errors of this adapter are counted in "
                               "model_errors, not logged", self.name, type(e).__name__, e, exc_info=e)
            return None
        if not (isinstance(out, (tuple, list)) and len(out) == 2
                and all(isinstance(o, torch.Tensor) for o in out)):
            raise ValueError(f"{self.name}: the model must return (traj (B, N, K, T, 5), logits (B, N, K)), "
                             f"got {type(out).__name__}")
        traj, logits = out
        B, N = obs.agent_mask.shape
        want = (B, N, self.num_modes, self.horizon, 5)
        if tuple(traj.shape) != want:
            raise ValueError(f"{self.name}: model traj: expected shape {want} (B, N, num_modes, horizon, 5), "
                             f"got {_shape(traj)}")
        if tuple(logits.shape) != want[:3]:
            raise ValueError(f"{self.name}: model logits: expected shape {want[:3]}, got {_shape(logits)}")
        dtp, dev = obs.history.dtype, obs.history.device
        return traj.to(device=dev, dtype=dtp), logits.to(device=dev, dtype=dtp)

    def predict(self, obs: SceneObservation, state=None) -> PredictorOutput:
        obs.validate(strict=False)
        c = self.config
        hist = check_history(obs, c.min_history)
        B, N = obs.agent_mask.shape
        run = self._run(obs)
        failed = run is None
        if failed:
            dtp, dev = obs.history.dtype, obs.history.device
            traj = torch.zeros(B, N, self.num_modes, self.horizon, 5, dtype=dtp, device=dev)
            logits = torch.zeros(B, N, self.num_modes, dtype=dtp, device=dev)
        else:
            traj, logits = run
        bad_out = (~torch.isfinite(traj).flatten(2).all(-1)
                   | torch.isnan(logits).any(-1) | torch.isposinf(logits).any(-1)
                   | torch.isneginf(logits).all(-1))
        # non-finite rows are replaced before the conversion so their NaN touches nothing
        traj = torch.where(bad_out[..., None, None, None], torch.zeros_like(traj), traj)
        logits = torch.where(bad_out[..., None], torch.zeros_like(logits), logits)
        mix = trajectories_to_mixture(traj, logits, hist.current[..., :2], hist.current[..., 2], c.frame,
                                      obs.agent_mask, c.log_sigma_min, c.log_sigma_max, c.rho_limit, c.jitter)
        reason = dict(hist.reason)
        reason["invalid_output"] = bad_out & obs.agent_mask
        reason["model_error"] = obs.agent_mask & failed
        return self.finish(obs, mix.means, mix.covs, mix.probs, reason)
