"""Speed modes: GLK's lane-keeping path, one mode per longitudinal intent.

GLK's modes are lanes at the agent's current speed (:mod:`.glk`). Where agents
keep their lane (the lane-change scenes), what tells a defensive driver from an
aggressive one is longitudinal: does it yield (slow down), hold its speed or
close the gap? With lanes-only modes the ego's behaviour model cannot tell these
apart (every mode has the same speed), so its belief over φ hardly moves
(measured: ±0.06 on φ₂ over a whole episode). This predictor keeps GLK's
lane-keeping ('keep') mode and re-times it, K = len(accelerations) modes:

    s_k(t) = v0 t + ½ a_k t²   with the speed v0 + a_k t held in [0, max_speed]

along the 'keep' mean path (the displacement Δs_k(t) = s_k(t) - v0 t is added
along that path's tangent: exact on straight lanes, a small-angle
approximation on curves), with GLK's 'keep' covariances. GLK's left / right
modes are dropped (K stays small for the planner).

Mode probabilities: a prior, then a recursive Bayes update from the observed
speed: the speed v_k(1) = clamp(v0 + a_k dt) that each mode predicted one step
earlier against the speed observed now, N(v_obs; v_k(1), speed_sigma²), mixed
with a floor as in GLK (a hidden-Markov-like switching chance). The same
per-mode log-likelihoods are returned as ``mode_log_likelihood`` for the
particle-belief update (DESIGN.md item 9 weights particles by "the likelihood
of the observed motion under the modes": here, the observed speed change,
which separates yielding from holding speed within one step, where the
position one step ahead differs by only ½ a dt² ≈ 1 cm).

Shape letters: B scenes, N agents, K speed modes, T steps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..config import ConfigError
from ..observation import SceneObservation
from ..types import _Batch, _shape
from .base import Predictor, PredictorConfig, PredictorOutput, check_history, generic_fallback, register_predictor
from .glk import GLKPredictor, GLKState

Tensor = torch.Tensor


@dataclass(frozen=True)
class SpeedModesConfig(PredictorConfig):
    """Fields beyond :class:`PredictorConfig` (``num_modes`` must equal
    ``len(accelerations)``):

        accelerations: [m/s²] one constant acceleration per mode, ascending:
            yield, hold, close up. ±1.5: a defensive reward driver yields to a car
            that noses in at about -1 to -1.5 m/s² (measured in A.1); a yield mode
            of -2.5 explained that worse than holding speed did, so the belief
            read a yielding driver as aggressive.
        prior: prior mode probabilities (renormalised), each > 0.
        floor: lower bound on every mode's probability, in [0, 1/K).
        speed_sigma: [m/s] std of the observed speed around a mode's one-step
            prediction: 0.05 m/s, a third of the 0.15 m/s between neighbouring
            modes' one-step speeds, so one step of yielding or holding tells the
            modes apart by about 1-4 nats (at 0.15, by 0.2: the belief needed
            seconds to move, measured in A.1).
        max_speed: [m/s] speed cap of the accelerating mode.
    """

    num_modes: int = 3
    accelerations: tuple[float, ...] = (-1.5, 0.0, 1.5)
    prior: tuple[float, ...] = (0.25, 0.5, 0.25)
    floor: float = 0.02
    speed_sigma: float = 0.05
    max_speed: float = 40.0

    def check(self, path: str) -> None:
        super().check(path)
        K = len(self.accelerations)
        if self.num_modes != K:
            raise ConfigError(f"{path}.num_modes: expected len(accelerations) = {K}, got {self.num_modes}")
        if any(b <= a for a, b in zip(self.accelerations, self.accelerations[1:])):
            raise ConfigError(f"{path}.accelerations: expected ascending distinct values, got {self.accelerations}")
        if len(self.prior) != K or not all(p > 0 for p in self.prior):
            raise ConfigError(f"{path}.prior: expected {K} probabilities > 0, got {self.prior}")
        if not 0 <= self.floor < 1.0 / K:
            raise ConfigError(f"{path}.floor: expected a value in [0, 1/{K}), got {self.floor}")
        for name in ("speed_sigma", "max_speed"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SpeedModesState(_Batch):
    """Memory between steps: glk (GLK's own state), probs (B, N, K) after the last
    update, step_speed (B, N, K) [m/s] each mode's speed one step ahead predicted
    last step, known (B, N) bool (both hold a value)."""

    glk: GLKState
    probs: Tensor
    step_speed: Tensor
    known: Tensor

    def check(self, batch_size: int, num_agents: int, num_modes: int) -> "SpeedModesState":
        want = (batch_size, num_agents, num_modes)
        if tuple(self.probs.shape) != want:
            raise ValueError(f"state.probs: expected shape {want} (from the observation), "
                             f"got {_shape(self.probs)}; call init_state for this batch")
        return self


def speed_profile(v0: Tensor, accel: Tensor, times: Tensor, max_speed: float) -> tuple[Tensor, Tensor]:
    """Distance and speed under constant acceleration with the speed held in
    [0, max_speed]: v0 (B, N), accel (K,), times (T,) -> s, v (B, N, K, T)."""
    v0 = v0[..., None, None].clamp(0.0, max_speed)
    a = accel[:, None]
    # time until the speed hits its bound (inf where it never does)
    bound = torch.where(a < 0, torch.zeros_like(v0), torch.full_like(v0, max_speed))
    t_hit = torch.where(a == 0, torch.full_like(v0 * a, math.inf), (bound - v0) / torch.where(a == 0, 1.0, a))
    tc = torch.minimum(times, t_hit)
    v = v0 + a * tc
    s = v0 * tc + 0.5 * a * tc * tc + v * (times - tc)
    return s, v


@register_predictor("glk_speed")
class SpeedModesPredictor(Predictor):
    """GLK's lane-keeping path with one mode per constant acceleration (see the
    module docstring). Stateful: pass the returned state to the next call.

    Fallbacks are GLK's: agents GLK substitutes (``GENERIC_REASONS``: short
    history, stale, non-finite, invalid_output, model_error) get the wide
    fallback; off-lane agents follow GLK's constant-velocity path.
    """

    config_class = SpeedModesConfig

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        c = self.config
        self.glk = GLKPredictor(horizon=c.horizon, dt=c.dt, min_history=c.min_history,
                                fallback_sigma0=c.fallback_sigma0, fallback_growth=c.fallback_growth)

    @property
    def num_modes(self) -> int:
        return len(self.config.accelerations)

    def init_state(self, batch_size: int, num_agents: int, device=None, dtype=torch.float32) -> SpeedModesState:
        B, N, K = batch_size, num_agents, self.num_modes
        z = dict(device=device, dtype=dtype)
        return SpeedModesState(glk=self.glk.init_state(B, N, device, dtype), probs=torch.zeros(B, N, K, **z),
                               step_speed=torch.zeros(B, N, K, **z),
                               known=torch.zeros(B, N, device=device, dtype=torch.bool))

    @property
    def mode_names(self) -> tuple[str, ...]:
        def name(a: float) -> str:
            return "hold" if a == 0 else f"{'yield' if a < 0 else 'close up'} ({a:+g} m/s²)"
        return tuple(name(a) for a in self.config.accelerations)

    def predict(self, obs: SceneObservation, state: Optional[SpeedModesState] = None) -> PredictorOutput:
        c = self.config
        B, N = obs.agent_mask.shape
        K, T = self.num_modes, self.horizon
        dev, dtp = obs.history.device, obs.history.dtype
        state = (self.init_state(B, N, dev, dtp) if state is None
                 else state.check(B, N, K).to(dev, dtp))
        base = self.glk.predict(obs, state.glk)
        hist = check_history(obs, c.min_history)
        ok = hist.ok
        x0 = hist.current
        v0 = x0[..., 3].clamp_min(0.0)

        keep_mean = base.mixture.means[:, :, 0]  # (B, N, T, 2)
        keep_cov = base.mixture.covs[:, :, 0]
        # tangent of the keep path (from the current position), the heading where it stands still
        pts = torch.cat([x0[:, :, None, :2], keep_mean], dim=2)
        d = pts[:, :, 1:] - pts[:, :, :-1]
        norm = d.norm(dim=-1, keepdim=True)
        head = torch.stack([torch.cos(x0[..., 2]), torch.sin(x0[..., 2])], -1)[:, :, None].expand_as(d)
        tangent = torch.where(norm > 1e-6, d / norm.clamp_min(1e-6), head)

        accel = torch.tensor(c.accelerations, device=dev, dtype=dtp)
        t = torch.arange(1, T + 1, device=dev, dtype=dtp) * c.dt
        s, _ = speed_profile(v0, accel, t, c.max_speed)  # (B, N, K, T)
        ds = s - v0[..., None, None] * t
        means = keep_mean[:, :, None] + ds[..., None] * tangent[:, :, None]
        covs = keep_cov[:, :, None].expand(B, N, K, T, 2, 2)

        # Bayes update from the observed speed (see the module docstring)
        prior = torch.tensor(c.prior, device=dev, dtype=dtp)
        prior = (prior / prior.sum()).expand(B, N, K)
        has = ok & state.known
        ll = -0.5 * ((v0[..., None] - state.step_speed) / c.speed_sigma) ** 2 \
            - math.log(c.speed_sigma * math.sqrt(2 * math.pi))
        ll = torch.where(has[..., None], ll, torch.zeros_like(ll))
        tiny = torch.finfo(dtp).tiny
        prev = torch.where(state.known[..., None], state.probs, prior)
        q = torch.softmax(torch.log(prev.clamp_min(tiny)) + ll, dim=-1)
        probs = c.floor + (1.0 - K * c.floor) * q
        _, v1 = speed_profile(v0, accel, torch.tensor([obs.dt], device=dev, dtype=dtp), c.max_speed)
        new_state = SpeedModesState(
            glk=base.state, probs=torch.where(ok[..., None], probs, state.probs),
            step_speed=torch.where(ok[..., None], v1[..., 0], state.step_speed), known=ok | (state.known & obs.agent_mask))

        reason = dict(base.reason)
        generic = generic_fallback(reason)  # short_history | stale | non_finite | invalid_output | model_error
        out = self.finish(obs, means, covs, probs, reason, new_state, substitute=generic)
        return PredictorOutput(mixture=out.mixture, fallback=out.fallback, reason=out.reason, state=new_state,
                               mode_log_likelihood=ll, mode_log_likelihood_mask=has)
