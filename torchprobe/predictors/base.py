"""Predictor interface, its output, the shared fallback, and the registry.

A predictor maps a :class:`~torchprobe.observation.SceneObservation` to the
Gaussian mixture the planner consumes (DESIGN.md "Predictors"):
``means (B, N, K, T, 2)``, ``covs (B, N, K, T, 2, 2)``, ``probs (B, N, K)``,
``mask (B, N)`` (= ``obs.agent_mask``). Prediction step k (k = 1..T) is at
time ``k * dt`` after now (the last history step).

Per-batch state protocol: ``state = p.init_state(B, N, device, dtype)`` once
per episode batch, then each control step ``out = p.predict(obs, state)`` and
``state = out.state``. A stateless predictor returns ``None`` and ignores it.
Agent slot n must hold the same agent from step to step.

Robustness contract, for every registered predictor: ``predict`` never raises
on bad *values* (NaN/Inf, a too-short history, an agent off every lane), only
on a programming error (wrong shapes or types). Such agents get a documented
fallback, are marked in ``fallback`` and say why in ``reason``; the mixture
always passes ``GaussianMixture.validate()`` and holds no NaN/Inf anywhere.
Every predictor's raw output goes through :meth:`Predictor.finish`, which also
refuses (``invalid_output``, per agent) outputs that are finite but not sane:
a mean farther than ``max_mean_distance`` from the agent's current position, a
σ beyond ``max_sigma`` (see :func:`sane_mixture_rows`). A model that raises
(the external adapter's user model) gives ``model_error`` for the agents of the
call instead of an exception.
An older history step holding NaN/Inf counts as unobserved (it only shortens
the history); a NaN/Inf in the current step, which every prediction starts
from, is ``non_finite``.
"""
from __future__ import annotations

import dataclasses
import difflib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Mapping, NamedTuple, Optional

import torch

from ..config import CheckedConfig, ConfigError, from_dict, to_dict
from ..registry import registrar
from ..observation import SceneObservation
from ..types import GaussianMixture

Tensor = torch.Tensor

#: Entries whose magnitude exceeds this (m, rad or m/s) count as garbage, like NaN:
#: they would overflow squares in float32 and no road scene has them.
MAX_ABS = 1e6

#: Reasons whose agents always get :func:`fallback_prediction` (in every predictor);
#: predictors may add their own (GLK's ``off_lane`` / ``no_lane`` keep a degraded
#: prediction of the predictor's own).
GENERIC_REASONS = ("short_history", "stale", "non_finite", "invalid_output", "model_error")

# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PredictorConfig(CheckedConfig):
    """Fields every predictor has. Subclass it (frozen) for a predictor's own fields.

    The fallback (see :func:`fallback_prediction`) is deliberately wide: it is used
    when the predictor does not know what an agent does, and the planner should keep
    its distance from such an agent.
    """

    horizon: int = 25  # T, prediction steps
    dt: float = 0.1  # [s] spacing of the prediction steps
    num_modes: int = 3  # K, modes per agent
    min_history: int = 2  # fewer finite observed steps than this -> fallback (short_history)
    fallback_sigma0: float = 2.0  # [m] std of the fallback Gaussian at t = 0 (isotropic)
    fallback_growth: float = 2.0  # [m/s] growth of that std: σ(t)² = σ0² + (g t)²
    # Sanity bounds on the predictor's own output (beyond them: invalid_output, fallback).
    # No road agent gets 1 km away within a planning horizon (25 steps of 0.1 s: 2.5 s);
    # raise it for horizons of tens of seconds at highway speed.
    max_mean_distance: float = 1000.0  # [m] farthest a mode's mean may be from the agent's current position
    max_sigma: float = 1000.0  # [m] largest std (sqrt of a covariance's largest eigenvalue) accepted

    def check(self, path: str) -> None:
        for name in ("horizon", "num_modes", "min_history"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{path}.{name}: expected an integer >= 1, got {getattr(self, name)}")
        for name in ("dt", "fallback_sigma0"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")
        if not self.fallback_growth >= 0:
            raise ConfigError(f"{path}.fallback_growth: expected a value >= 0, got {self.fallback_growth}")
        for name in ("max_mean_distance", "max_sigma"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")


def build_config(cls, config=None, overrides: Optional[Mapping[str, Any]] = None, path: str = "predictor"):
    """A frozen ``cls`` from an instance, a mapping or None, plus keyword overrides,
    through the strict loader (unknown keys and bad values raise ``ConfigError``
    naming ``path.key``, with a did-you-mean)."""
    if config is None:
        data: dict = {}
    elif isinstance(config, cls):
        data = to_dict(config)
    elif dataclasses.is_dataclass(config):
        raise ConfigError(f"{path}: expected {cls.__name__} or a mapping, got {type(config).__name__}")
    elif isinstance(config, Mapping):
        data = dict(config)
    else:
        raise ConfigError(f"{path}: expected {cls.__name__} or a mapping, got {type(config).__name__} {config!r}")
    data.update(overrides or {})
    return from_dict(cls, data, path)


# --------------------------------------------------------------------------- output


@dataclass(frozen=True)
class PredictorOutput:
    """One prediction step's result.

    Fields:
        mixture: the prediction; ``mask`` is ``obs.agent_mask``; always valid.
        fallback: (B, N) bool, real agents not predicted by the predictor's own model.
        reason: name -> (B, N) bool, why (several may hold at once; each implies
            ``fallback``). Keys are the checks the predictor ran, e.g.
            ``short_history``, ``stale``, ``non_finite`` (input checks),
            ``invalid_output`` (the predictor's output for the agent is non-finite,
            not a valid mixture or beyond the config's sanity bounds),
            ``model_error`` (the model raised; every agent of the call), ``off_lane``,
            ``no_lane``. :data:`GENERIC_REASONS` always get the shared fallback.
        state: pass it to the next ``predict`` call (None for stateless predictors).
        mode_log_likelihood: optional (B, N, K), log-likelihood of what was observed
            now under each mode of the *previous* call's prediction, for predictors
            whose modes differ in something other than the next position (e.g.
            speed); the belief update uses it where ``mode_log_likelihood_mask
            (B, N)`` is True, and the position one step ahead elsewhere.
    """

    mixture: GaussianMixture
    fallback: Tensor
    reason: dict[str, Tensor]
    state: Any = None
    mode_log_likelihood: Optional[Tensor] = None
    mode_log_likelihood_mask: Optional[Tensor] = None


# --------------------------------------------------------------------------- history checks


class HistoryCheck(NamedTuple):
    """Per-agent reading of an observation's history.

    Fields:
        current: (B, N, 4) the current state, zeros where not ``ok`` (safe for math).
        ok: (B, N) bool, real agent whose current state is observed and finite and
            which has at least ``min_history`` finite observed steps.
        finite: (B, N, H) bool, observed, real and finite (all 4 entries) steps.
        reason: ``short_history`` (fewer than ``min_history`` finite steps),
            ``stale`` (the current step is not observed), ``non_finite`` (the current
            step is observed but holds NaN/Inf); each (B, N) bool, real agents only.
    """

    current: Tensor
    ok: Tensor
    finite: Tensor
    reason: dict[str, Tensor]


def generic_fallback(reason: Mapping[str, Tensor]) -> Tensor:
    """(B, N) bool: the union of the :data:`GENERIC_REASONS` present in ``reason``
    (the agents that get :func:`fallback_prediction` whatever the predictor)."""
    out = None
    for name in GENERIC_REASONS:
        if name in reason:
            out = reason[name] if out is None else out | reason[name]
    if out is None:
        raise KeyError(f"reason holds none of {GENERIC_REASONS}")
    return out


def _finite(t: Tensor) -> Tensor:
    return torch.isfinite(t) & (t.abs() < MAX_ABS)


def check_history(obs: SceneObservation, min_history: int = 2) -> HistoryCheck:
    """Sort agents into usable and fallback ones; see :class:`HistoryCheck`."""
    real = obs.agent_mask
    observed = obs.history_mask & real[:, :, None]
    finite = observed & _finite(obs.history).all(-1)
    short = real & (finite.sum(-1) < min_history)
    stale = real & ~observed[:, :, -1]
    non_finite = real & observed[:, :, -1] & ~finite[:, :, -1]
    ok = real & finite[:, :, -1] & ~short
    cur = torch.where(ok[..., None], obs.history[:, :, -1], torch.zeros_like(obs.history[:, :, -1]))
    return HistoryCheck(cur, ok, finite, {"short_history": short, "stale": stale, "non_finite": non_finite})


# --------------------------------------------------------------------------- fallback


def fallback_prediction(obs: SceneObservation, num_modes: int, horizon: int, dt: float,
                        sigma0: float = 2.0, growth: float = 2.0) -> GaussianMixture:
    """The prediction for an agent the predictor cannot handle.

    Constant velocity (heading, speed) from the agent's last finite observed
    state, extrapolated from that state's own time (so a stale state is carried
    forward to now); if no step is finite, zero velocity at the last finite
    position; if no position is finite either, position (0, 0). Isotropic
    covariance ``(σ0² + (g τ)²) I``, τ the time since that state. Probability 1 on
    mode 0 and 0 on the others, which are copies of mode 0.

    Args:
        obs: the observation (history (B, N, H, 4), masks).
        num_modes: K; horizon: T; dt: [s] prediction step.
        sigma0: [m]; growth: [m/s].
    Returns:
        GaussianMixture with means (B, N, K, T, 2), mask = obs.agent_mask. Entries
        of padding agents are finite placeholders.
    """
    hist = obs.history
    B, N, H, _ = hist.shape
    dev, dtp = hist.device, hist.dtype
    observed = obs.history_mask & obs.agent_mask[:, :, None]
    fin = _finite(hist)
    state_ok = observed & fin.all(-1)  # (B, N, H)
    pos_ok = observed & fin[..., :2].all(-1)
    steps = torch.arange(H, device=dev)

    def last(ok: Tensor) -> tuple[Tensor, Tensor]:
        j = torch.where(ok, steps, torch.full_like(steps, -1)).amax(-1)  # (B, N), -1 = none
        row = torch.gather(hist, 2, j.clamp_min(0)[:, :, None, None].expand(B, N, 1, 4))[:, :, 0]
        return j, row

    j_state, s_state = last(state_ok)
    j_pos, s_pos = last(pos_ok)
    has_state, has_pos = j_state >= 0, j_pos >= 0
    zero = torch.zeros(B, N, device=dev, dtype=dtp)
    x = torch.where(has_state, s_state[..., 0], torch.where(has_pos, s_pos[..., 0], zero))
    y = torch.where(has_state, s_state[..., 1], torch.where(has_pos, s_pos[..., 1], zero))
    th = torch.where(has_state, s_state[..., 2], zero)
    v = torch.where(has_state, s_state[..., 3], zero)
    j = torch.where(has_state, j_state, torch.where(has_pos, j_pos, torch.full_like(j_pos, H - 1)))
    age = (H - 1 - j).to(dtp) * obs.dt  # (B, N) [s] since that state
    t = torch.arange(1, horizon + 1, device=dev, dtype=dtp) * dt
    tau = age[..., None] + t  # (B, N, T)
    mx = x[..., None] + v[..., None] * torch.cos(th)[..., None] * tau
    my = y[..., None] + v[..., None] * torch.sin(th)[..., None] * tau
    means = torch.stack([mx, my], -1)  # (B, N, T, 2)
    var = sigma0 ** 2 + (growth * tau) ** 2
    eye = torch.eye(2, device=dev, dtype=dtp)
    covs = var[..., None, None] * eye  # (B, N, T, 2, 2)
    K = num_modes
    probs = torch.zeros(B, N, K, device=dev, dtype=dtp)
    probs[..., 0] = 1.0
    return GaussianMixture(
        means=means[:, :, None].expand(B, N, K, horizon, 2).contiguous(),
        covs=covs[:, :, None].expand(B, N, K, horizon, 2, 2).contiguous(),
        probs=probs, mask=obs.agent_mask)


# --------------------------------------------------------------------------- helpers


def rotation(theta: Tensor) -> Tensor:
    """(...) angles -> (..., 2, 2) rotation matrices [[c, -s], [s, c]]."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def frame_covariance(var_along: Tensor, var_across: Tensor, theta: Tensor) -> Tensor:
    """R diag(var_along, var_across) Rᵀ in closed form: (...) -> (..., 2, 2), exactly symmetric."""
    c, s = torch.cos(theta), torch.sin(theta)
    xx = var_along * c * c + var_across * s * s
    yy = var_along * s * s + var_across * c * c
    xy = (var_along - var_across) * c * s
    return torch.stack([torch.stack([xx, xy], -1), torch.stack([xy, yy], -1)], -2)


def valid_mixture_rows(means: Tensor, covs: Tensor, probs: Tensor, atol: float = 1e-4) -> Tensor:
    """(B, N) bool: the agent's mixture is finite, SPD and its probabilities are a
    distribution (the checks of ``GaussianMixture.validate``, per agent)."""
    fin = (torch.isfinite(means).flatten(2).all(-1) & torch.isfinite(covs).flatten(2).all(-1)
           & torch.isfinite(probs).all(-1))
    a, b, c, d = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 0], covs[..., 1, 1]
    spd = ((a > 0) & (a * d - b * c > 0)).flatten(2).all(-1)
    dist = (probs >= 0).all(-1) & ((probs.sum(-1) - 1).abs() <= atol)
    return fin & spd & dist


def sane_mixture_rows(obs: SceneObservation, means: Tensor, covs: Tensor, probs: Tensor,
                      max_mean_distance: float, max_sigma: float, atol: float = 1e-4) -> Tensor:
    """(B, N) bool: :func:`valid_mixture_rows` and within the sanity bounds.

    Bounds: every mode's mean at most ``max_mean_distance`` [m] from the agent's
    current position (checked where the current step is observed and finite;
    agents without one are ``stale`` / ``non_finite`` and substituted anyway),
    and every covariance's largest eigenvalue at most ``max_sigma²`` [m²].
    Overflow-safe (hypot), so 1e30 in float32 counts as far, not as NaN.
    """
    ok = valid_mixture_rows(means, covs, probs, atol)
    cur = obs.history[:, :, -1]
    known = obs.history_mask[:, :, -1] & _finite(cur).all(-1)
    ref = torch.where(known[..., None], cur[..., :2], torch.zeros_like(cur[..., :2]))
    d = means - ref[:, :, None, None, :]
    far = (torch.hypot(d[..., 0], d[..., 1]) > max_mean_distance).flatten(2).any(-1) & known
    a, b, c = covs[..., 0, 0], 0.5 * (covs[..., 0, 1] + covs[..., 1, 0]), covs[..., 1, 1]
    lam = 0.5 * (a + c) + torch.hypot(0.5 * (a - c), b)  # largest eigenvalue of the symmetric part
    wide = (lam > max_sigma ** 2).flatten(2).any(-1)
    return ok & ~far & ~wide


# --------------------------------------------------------------------------- interface


class Predictor(ABC):
    """A prediction model; subclass, set ``config_class`` and implement ``predict``.

    Construct with a config instance or mapping and/or keyword overrides of its
    fields (``GLK(horizon=30, floor=0.05)``); they go through the strict loader.
    A learned model may also subclass ``torch.nn.Module`` (call
    ``torch.nn.Module.__init__(self)`` first).
    """

    name: ClassVar[str] = "predictor"
    config_class: ClassVar[type] = PredictorConfig

    def __init__(self, config=None, **overrides):
        self.config = build_config(self.config_class, config, overrides, path=self.name)

    @property
    def num_modes(self) -> int:
        """K, modes per agent."""
        return self.config.num_modes

    @property
    def horizon(self) -> int:
        """T, prediction steps."""
        return self.config.horizon

    @property
    def mode_names(self) -> tuple[str, ...]:
        """K short names of the modes, for legends ("mode 1", ... unless a predictor knows better)."""
        return tuple(f"mode {k + 1}" for k in range(self.num_modes))

    @property
    def dt(self) -> float:
        """[s] spacing of the prediction steps."""
        return self.config.dt

    def init_state(self, batch_size: int, num_agents: int, device=None, dtype=torch.float32) -> Any:
        """The state before the first step of an episode batch (None: stateless)."""
        return None

    @abstractmethod
    def predict(self, obs: SceneObservation, state: Any = None) -> PredictorOutput:
        """obs (B, N, H history) -> PredictorOutput with means (B, N, K, T, 2)."""

    def __call__(self, obs: SceneObservation, state: Any = None) -> PredictorOutput:
        return self.predict(obs, state)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, config={self.config!r})"

    # ---------------------------------------------------------------- for implementations

    def fallback(self, obs: SceneObservation) -> GaussianMixture:
        """:func:`fallback_prediction` with this predictor's K, T, dt and config."""
        c = self.config
        return fallback_prediction(obs, self.num_modes, self.horizon, self.dt, c.fallback_sigma0, c.fallback_growth)

    def finish(self, obs: SceneObservation, means: Tensor, covs: Tensor, probs: Tensor,
               reason: dict[str, Tensor], state: Any = None, substitute: Optional[Tensor] = None) -> PredictorOutput:
        """Assemble a safe :class:`PredictorOutput` from a predictor's raw tensors.

        Agents in ``substitute (B, N)`` (default: any ``reason``) get
        :meth:`fallback`; agents flagged in ``reason`` but not in ``substitute``
        keep the predictor's own degraded prediction (e.g. GLK's constant velocity
        for an agent off every lane). Real agents whose rows are non-finite, not
        a valid mixture or beyond the config's ``max_mean_distance`` /
        ``max_sigma`` (:func:`sane_mixture_rows`) are substituted too and flagged
        ``invalid_output``; padding agents get finite placeholders.

        Args:
            obs: the observation predicted from.
            means: (B, N, K, T, 2) the predictor's mode means.
            covs: (B, N, K, T, 2, 2) its covariances.
            probs: (B, N, K) its mode probabilities.
            reason: name -> (B, N) bool, why agents fall back.
            state: the predictor's state to return.
            substitute: (B, N) bool, the agents that get the fallback (default: any ``reason``).
        """
        real = obs.agent_mask
        reason = {k: v & real for k, v in reason.items()}
        covs = 0.5 * (covs + covs.transpose(-1, -2))
        c = self.config  # a user config not derived from PredictorConfig gets its defaults
        bad = real & ~sane_mixture_rows(obs, means, covs, probs,
                                        getattr(c, "max_mean_distance", PredictorConfig.max_mean_distance),
                                        getattr(c, "max_sigma", PredictorConfig.max_sigma))
        reason["invalid_output"] = reason.get("invalid_output", torch.zeros_like(bad)) | bad
        flagged = torch.zeros_like(real)
        for v in reason.values():
            flagged = flagged | v
        sub = (flagged if substitute is None else (substitute & real)) | bad
        # the host syncs below skip whole-batch passes in the common all-clean case
        if bool(sub.any()):
            fb = self.fallback(obs)
            s5, s3 = sub[:, :, None, None, None], sub[:, :, None]
            means = torch.where(s5, fb.means, means)
            covs = torch.where(s5[..., None], fb.covs, covs)
            probs = torch.where(s3, fb.probs, probs)
        mix = GaussianMixture(means=means, covs=covs, probs=probs, mask=real)
        if not bool(real.all()):
            mix = mix.sanitized()
        return PredictorOutput(mixture=mix, fallback=flagged, reason=reason, state=state)


# --------------------------------------------------------------------------- registry

PREDICTORS: dict[str, type[Predictor]] = {}


_register_predictor = registrar(PREDICTORS, "predictor", Predictor)


def register_predictor(name: str) -> Callable[[type[Predictor]], type[Predictor]]:
    """Class decorator: make a predictor available by ``name`` (e.g. in a YAML config)."""
    return _register_predictor(name)


def make_predictor(name: str, **kwargs) -> Predictor:
    """Build the predictor registered as ``name`` with ``kwargs`` (config fields,
    ``config=``, or a model for ``external``). Unknown names raise ``ConfigError``
    listing the known ones, with a did-you-mean."""
    if name not in PREDICTORS:
        known = sorted(PREDICTORS)
        hint = difflib.get_close_matches(str(name), known, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise ConfigError(f"predictor: unknown name {name!r}{extra}; known: {', '.join(known)}")
    return PREDICTORS[name](**kwargs)
