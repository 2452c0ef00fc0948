"""Constant-velocity predictor: the simplest baseline, and GLK's first ingredient.

Mode 0 moves each agent at its current speed along its current heading; the
other K - 1 modes are copies with probability 0 (so that a planner configured
for K modes can take it unchanged). The covariance is expressed in the heading
frame (along / across track) and grows with time t:

    σ(t)² = σ0² + (g t)² + (½ a t²)²

g for heading and speed errors, a for unmodelled acceleration (a constant
velocity model's error grows with t² on a curve or under braking).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config import ConfigError
from ..observation import SceneObservation
from .base import PredictorConfig, Predictor, PredictorOutput, check_history, frame_covariance, register_predictor

Tensor = torch.Tensor


def growing_variance(t: Tensor, sigma0: float, growth: float, accel: float = 0.0) -> Tensor:
    """σ(t)² = σ0² + (g t)² + (½ a t²)² for times ``t (...)`` [s] -> (...) [m²]."""
    return sigma0 ** 2 + (growth * t) ** 2 + (0.5 * accel * t * t) ** 2


def constant_velocity_gaussian(state: Tensor, times: Tensor, sigma0: float, growth_along: float,
                               growth_across: float, accel_along: float = 0.0,
                               accel_across: float = 0.0) -> tuple[Tensor, Tensor]:
    """Constant-velocity Gaussians for ``state (B, N, 4)`` at ``times (T,)`` [s].

    Returns:
        means (B, N, T, 2), covs (B, N, T, 2, 2), the covariance in the heading frame
        rotated into the world frame.
    """
    x, y, th, v = state.unbind(-1)
    t = times.to(state)
    mx = x[..., None] + (v * torch.cos(th))[..., None] * t
    my = y[..., None] + (v * torch.sin(th))[..., None] * t
    var_a = growing_variance(t, sigma0, growth_along, accel_along).expand(*state.shape[:-1], -1)
    var_c = growing_variance(t, sigma0, growth_across, accel_across).expand(*state.shape[:-1], -1)
    covs = frame_covariance(var_a, var_c, th[..., None].expand_as(var_a))
    return torch.stack([mx, my], -1), covs


@dataclass(frozen=True)
class ConstantVelocityConfig(PredictorConfig):
    """Constant velocity along the current heading at the current speed."""

    sigma0: float = 0.5  # [m] position std at t = 0, along and across track
    growth_along: float = 1.0  # [m/s] std growth along track (speed error)
    growth_across: float = 0.5  # [m/s] std growth across track (heading error)
    accel_along: float = 1.0  # [m/s²] unmodelled longitudinal acceleration (braking, speeding up)
    accel_across: float = 1.0  # [m/s²] unmodelled lateral acceleration (curves, lane changes)

    def check(self, path: str) -> None:
        super().check(path)
        if not self.sigma0 > 0:
            raise ConfigError(f"{path}.sigma0: expected a value > 0, got {self.sigma0}")
        for name in ("growth_along", "growth_across", "accel_along", "accel_across"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{path}.{name}: expected a value >= 0, got {getattr(self, name)}")


@register_predictor("constant_velocity")
class ConstantVelocityPredictor(Predictor):
    """Constant velocity (heading, speed), K modes, mode 0 with probability 1.

    Stateless. Fallback (``fallback_prediction``) for: ``short_history``,
    ``stale``, ``non_finite``, ``invalid_output`` (non-finite or beyond
    ``max_mean_distance`` / ``max_sigma``); it runs no model, so never ``model_error``.
    """

    config_class = ConstantVelocityConfig

    def predict(self, obs: SceneObservation, state=None) -> PredictorOutput:
        obs.validate(strict=False)
        c = self.config
        hist = check_history(obs, c.min_history)
        B, N = obs.agent_mask.shape
        K, T = self.num_modes, self.horizon
        dev, dtp = obs.history.device, obs.history.dtype
        times = torch.arange(1, T + 1, device=dev, dtype=dtp) * c.dt
        means, covs = constant_velocity_gaussian(hist.current, times, c.sigma0, c.growth_along, c.growth_across,
                                                 c.accel_along, c.accel_across)
        probs = torch.zeros(B, N, K, device=dev, dtype=dtp)
        probs[..., 0] = 1.0
        return self.finish(obs, means[:, :, None].expand(B, N, K, T, 2), covs[:, :, None].expand(B, N, K, T, 2, 2),
                           probs, dict(hist.reason))
