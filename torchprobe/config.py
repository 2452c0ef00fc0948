"""Frozen configuration dataclasses and a strict YAML loader.

Every hyperparameter lives in a frozen dataclass with a comment giving its unit.
YAML presets in ``configs/`` load into them with :func:`load_config`: an unknown
or misspelt key, a wrong type or an out-of-range value raises ``ConfigError``
naming the field (with a close-match suggestion), never a silent default.
"""
from __future__ import annotations

import contextvars
import dataclasses
import difflib
import functools
import math
import numbers
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Optional

import yaml


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads YAML 1.2 floats such as ``1e-3`` (YAML 1.1, and so
    plain ``safe_load``, reads a float without a dot as a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def safe_load(text: str, source: str = "<string>"):
    """``yaml.load`` with the safe loader above (no arbitrary objects, ever).

    Raises:
        ConfigError: malformed YAML or a tag the safe loader refuses
            (``!!python/...``), naming ``source`` with line and column.
    """
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        raise ConfigError(_yaml_message(source, e)) from None


def _yaml_message(source: str, e: yaml.YAMLError) -> str:
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
    what = " ".join(str(getattr(e, "problem", None) or e).split())
    return f"{where}: invalid YAML ({what})"


def read_yaml_file(path: str | Path):
    """Parse a YAML file with :func:`safe_load`; a binary file is a ``ConfigError``.

    ``OSError`` (missing file, a directory, no permission) passes through for the
    caller to report.
    """
    raw = Path(path).read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {e.start}: {raw[e.start]:#04x})") from None
    if "\x00" in text:
        raise ConfigError(f"{path}: not a text file (it contains NUL bytes)")
    return safe_load(text, str(path))


class ConfigError(ValueError):
    """A config value or key that cannot be accepted; the message names the field."""


#: The dotted path of the config being built by :func:`from_dict` ("config.planner"),
#: so that a config checking itself names its fields as the YAML does.
_PATH: contextvars.ContextVar[Optional[str]] = contextvars.ContextVar("torchprobe_config_path", default=None)


class CheckedConfig:
    """Base of the frozen config dataclasses: each checks itself on construction.

    Built in Python or from YAML, a config gets the same checks: every field's
    type (ints, finite floats, Literal names with a did-you-mean, tuple lengths;
    a list becomes a tuple, an int a float), then the class's own
    ``check(path)`` (ranges, consistency). A wrong config raises
    :class:`ConfigError` naming ``Class.field`` (or ``config.section.field``
    when loaded), and never runs.
    """

    def __post_init__(self) -> None:
        path = _PATH.get() or type(self).__name__
        hints = _type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            coerced = _coerce(f"{path}.{f.name}", hints[f.name], value)
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
        check = getattr(self, "check", None)
        if check is not None:
            check(path)


@functools.lru_cache(maxsize=None)
def _type_hints(cls) -> dict:
    return typing.get_type_hints(cls)


# --------------------------------------------------------------------------- objective


@dataclass(frozen=True)
class RiskConfig(CheckedConfig):
    """Mode risk r = p_k (1 + exp(-α W)) (DESIGN.md item 4)."""

    alpha: float = 0.25  # [1/m] exp(-αW) halves every ln2/α ≈ 2.8 m of Wasserstein distance
    ego_sigma0: float = 0.5  # [m] ego tracking error std at t = 0
    ego_sigma_growth: float = 0.2  # [m/s] growth of that std over the horizon
    about: Literal["plan", "reference"] = "plan"  # Gaussian centred on the plan (paper: reference)

    def check(self, path: str) -> None:
        _positive(path, "alpha", self.alpha)
        _positive(path, "ego_sigma0", self.ego_sigma0)
        _non_negative(path, "ego_sigma_growth", self.ego_sigma_growth)


@dataclass(frozen=True)
class BarrierConfig(CheckedConfig):
    """Soft barrier softplus(-β (|x - μ|_{C^-1} - L r)) (DESIGN.md item 5)."""

    L: float = 4.0  # [σ] safe distance (paper "4 m"; the norm is Mahalanobis)
    # [1/σ] barrier sharpness. Table I's 0.02 makes the barrier nearly flat: for a
    # p = 1 mode its cost is 0.78 when touching it and still 0.67 at 10σ, so a plan
    # keeps almost no distance. At 1.0 the same two values are 8.0 and 0.13.
    beta: float = 1.0

    def check(self, path: str) -> None:
        _positive(path, "L", self.L)
        _positive(path, "beta", self.beta)


@dataclass(frozen=True)
class UtilityConfig(CheckedConfig):
    """Tracking cost Σ |x - x̄|²_Q + |u|²_R with diagonal Q and R (DESIGN.md item 2)."""

    # [x (along) 1/m², y (across) 1/m², θ 1/rad², v s²/m²], the position error in
    # world x / y or in the reference's frame (``frame``, torchprobe.tracking);
    # on a road along +x the first is along it. Along is weighted lightly because
    # the reference's position along the path is only where the ego would be at
    # the desired speed: speed tracking carries that intent, and the ego must be
    # free to open or close gaps. Across is 2: at 0.5 the ego would
    # straddle the lane line for the rest of an episode beside drivers who do
    # not yield (the information term outweighed the lateral error); at 2 it
    # drops back behind them instead (A.3, tests/runner/test_outcomes.py).
    q: tuple[float, float, float, float] = (0.05, 2.0, 0.5, 0.5)
    # "world": the position error in x / y (roads along +x); "reference": along
    # and across the reference's heading (routes in any direction)
    frame: Literal["world", "reference"] = "world"
    r: tuple[float, float] = (0.1, 1.0)  # [a s⁴/m², ω s²/rad²]

    def check(self, path: str) -> None:
        if self.frame not in ("world", "reference"):
            raise ConfigError(f"{path}.frame: expected 'world' or 'reference', got {self.frame!r}")
        for name in ("q", "r"):
            for i, v in enumerate(getattr(self, name)):
                _non_negative(path, f"{name}[{i}]", v)


@dataclass(frozen=True)
class BehaviourConfig(CheckedConfig):
    """The ego's model of the agents (DESIGN.md items 6-7)."""

    rationality: float = 0.2  # λ [1/reward]; R sums 25 steps of m-scale features
    # [m] d_max of the smooth saturation d_max tanh(d/d_max). 20, not 10: over the
    # 2.5 s horizon a cap of 10 flattens the distance a yielding driver gains from a
    # car 7 m ahead so much that even a defensive φ = (0.2, 0.6, 0.2) "prefers" to
    # hold its speed, and no particle predicts the yield the ego then observes
    # (measured in A.1: p̂(yield) 0.68 for defensive, 0.01 for aggressive at 20;
    # both ~0 at 10, and the belief hardly moved).
    distance_cap: float = 20.0

    def check(self, path: str) -> None:
        _positive(path, "rationality", self.rationality)
        _positive(path, "distance_cap", self.distance_cap)


@dataclass(frozen=True)
class InfoConfig(CheckedConfig):
    """Information gain and its risk cutoff (DESIGN.md item 8)."""

    tau: float = 1.5  # cutoff threshold, on the scale below
    tau_scale: Literal["raw", "per_mode"] = "per_mode"  # raw: r > τ (paper); per_mode: r/p_k > τ
    variant: Literal["kl", "expected"] = "kl"  # kl: paper's (1/K) Σ_k KL(b||b'_k); expected: mutual information

    def check(self, path: str) -> None:
        _positive(path, "tau", self.tau)


@dataclass(frozen=True)
class ObjectiveConfig(CheckedConfig):
    """α1 utility + α2 safety - α3 Σ_i Info^i (DESIGN.md item 10)."""

    alpha1: float = 0.9  # utility weight (Table I)
    # safety weight. Table I's 0.9 lets the plan cut 5σ into a slower leader's
    # barrier rather than brake (tracking errors in m² outweigh it); 10 keeps the
    # plan within about 2σ of the barrier in the same scene (tests/test_planner.py).
    alpha2: float = 10.0
    # information weight; 0 disables probing. Table I's 0.1 is on the paper's
    # scale; here information (nats, O(1)) competes with a utility in m² summed
    # over 25 steps, and 0.1 changes no plan measurably; at 100 the probing plan
    # gains clearly more information than the no-probing one (tests/test_planner.py)
    # and, in closed loop, noses into the gap beside it (A.1 merges in front of the
    # defensive driver at 50 and 100; at 30 it drops back as no probing does).
    alpha3: float = 100.0
    dt: float = 0.1  # [s] step
    horizon: int = 25  # T steps (2.5 s, Table I)
    # [m/s] below this speed the yaw rate a plan gets shrinks in proportion to the speed
    # (dynamics.yaw_authority; 0: the paper's unicycle, which turns on the spot). The
    # scenes' ego, a 5 m kinematic bicycle steering ±45°, turns at most 0.179 v rad/s:
    # the 0.5 rad/s bound from 2.8 m/s up
    turn_speed: float = 2.8
    risk: RiskConfig = field(default_factory=RiskConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    utility: UtilityConfig = field(default_factory=UtilityConfig)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    info: InfoConfig = field(default_factory=InfoConfig)

    def check(self, path: str) -> None:
        for name in ("alpha1", "alpha2", "alpha3"):
            _non_negative(path, name, getattr(self, name))
        _positive(path, "dt", self.dt)
        _positive(path, "horizon", self.horizon)
        _non_negative(path, "turn_speed", self.turn_speed)


# --------------------------------------------------------------------------- agents

#: φ of an aggressive agent (paper Sec. V-A): speed, distance, lane keeping.
PHI_AGGRESSIVE = (0.5, 0.25, 0.25)
#: φ of a defensive agent (paper Sec. V-A).
PHI_DEFENSIVE = (0.2, 0.6, 0.2)
#: Mean φ of an aggressive agent in the Monte Carlo scenes (paper Sec. V-C).
PHI_AGGRESSIVE_MC = (0.5, 0.3, 0.3)


def _default_candidates() -> tuple[float, ...]:
    return tuple(-5.0 + 0.5 * i for i in range(17))  # -5.0, -4.5, ..., 3.0


@dataclass(frozen=True)
class DriverConfig(CheckedConfig):
    """The lane-change drivers' reward model (:mod:`torchprobe.driver_model`): how a
    :class:`~torchprobe.envs.reward_driver.RewardDriver` evaluates its candidate
    accelerations, and how the belief's ``observation: driver`` scores them.
    Body sizes default to highway-env's ``Vehicle.LENGTH`` / ``WIDTH``."""

    horizon: float = 3.0  # [s] look-ahead of the reward sum (T = horizon / dt steps)
    dt: float = 0.1  # [s] step of the reward sum
    # [m/s²] candidate constant accelerations, ascending; 0 must be one of them so
    # that a driver at v̄ with nobody near holds its speed exactly
    candidates: tuple[float, ...] = field(default_factory=_default_candidates)
    distance_cap: float = 12.0  # [m] d_max of d_sat(d) = d_max tanh(d / d_max)
    lateral_weight: float = 4.0  # κ [-], weight of the side-to-side clearance in d
    vehicle_length: float = 5.0  # [m] L, body length of every vehicle
    vehicle_width: float = 2.0  # [m] W, body width of every vehicle
    min_gap: float = 2.0  # [m] bumper gap to a leader in its lane the agent never plans below
    # [-] weight of the vehicles behind the agent now in its distance sum (those
    # ahead count 1). 0: a driver keeps its distance from what it could run into
    # and leaves the gap behind it to its follower, as IDM does; with 1 the car
    # behind cancels the one cutting in ahead, and a defensive agent with a
    # follower 14 m back did not yield to a car nosing in 6.5 m ahead, centre
    # to centre (A.2).
    rear_weight: float = 0.0
    max_speed: float = 40.0  # [m/s] speed cap (highway-env's Vehicle.MAX_SPEED)

    def check(self, path: str) -> None:
        steps = self.horizon / self.dt
        if self.dt <= 0 or self.horizon <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"{path}: horizon {self.horizon} s must be a positive multiple of dt {self.dt} s")
        c = self.candidates
        if not c or any(b <= a for a, b in zip(c, c[1:])) or 0.0 not in c:
            raise ConfigError(f"{path}: candidates must be ascending, distinct and include 0")
        for name in ("distance_cap", "vehicle_length", "vehicle_width", "max_speed"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{path}: {name} must be positive")
        if self.lateral_weight < 0 or self.min_gap < 0:
            raise ConfigError(f"{path}: lateral_weight and min_gap must be non-negative")
        if not 0.0 <= self.rear_weight <= 1.0:
            raise ConfigError(f"{path}: rear_weight must be in [0, 1], got {self.rear_weight!r}")

    @property
    def steps(self) -> int:
        """T, the number of reward steps."""
        return int(round(self.horizon / self.dt))


@dataclass(frozen=True)
class UpdateModel(CheckedConfig):
    """The reward model the belief's update scores the modes with (observations
    "speed_modes" and "prediction"), where it differs from the planner's
    (``planner.objective.behaviour``): fitted to recorded updates by
    ``torchprobe behaviour fit`` (:mod:`torchprobe.runner.behaviour_fit`). The
    planner's information term and mode probabilities keep the planner's model."""

    rationality: Optional[float] = None  # λ [1/reward]; None: the planner's
    distance_cap: Optional[float] = None  # [m] d_max; None: the planner's
    # [-] factors on the speed, distance and lane-keeping features (1: the planner's
    # features; the distance's is 1 by convention, λ carries the common scale)
    feature_scales: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def check(self, path: str) -> None:
        for name in ("rationality", "distance_cap"):
            if getattr(self, name) is not None:
                _positive(path, name, getattr(self, name))
        for i, v in enumerate(self.feature_scales):
            _positive(path, f"feature_scales[{i}]", v)

    def resolve(self, behaviour: "BehaviourConfig") -> tuple[float, float, tuple[float, float, float]]:
        """(λ, d_max, feature scales), the planner's ``behaviour`` where unset."""
        lam = behaviour.rationality if self.rationality is None else self.rationality
        cap = behaviour.distance_cap if self.distance_cap is None else self.distance_cap
        return float(lam), float(cap), tuple(float(v) for v in self.feature_scales)


@dataclass(frozen=True)
class BeliefConfig(CheckedConfig):
    """Particle belief over φ (DESIGN.md item 9)."""

    num_particles: int = 100  # M (with prior "types", a multiple of the number of types)
    # the prior over φ: "gaussian", one N(prior_mean, diag(prior_std²)) cloud; "types",
    # a mixture of the driver types below, num_particles / C particles per type, each
    # type's mass kept through resampling (a regime-switching filter: a type the
    # evidence has all but ruled out is still there when a driver switches to it).
    # "types" with observation "driver" reads the lane-change drivers far better, and
    # the planner then weighs the modes by the drivers' model too, per candidate
    # (runner/driver_modes.py); opt-in, because once the belief is sure the probing
    # planner's information term vanishes and A.1 and A.2 merge behind the last car
    # (docs/evaluation.md#the-drivers-own-model-as-the-belief)
    prior: Literal["gaussian", "types"] = "gaussian"
    # [φ] the types' mean φ, C of them: the Monte Carlo scenes' aggressive and defensive
    # means (paper Sec. V)
    type_means: tuple[tuple[float, float, float], ...] = (PHI_AGGRESSIVE_MC, PHI_DEFENSIVE)
    type_std: float = 0.05  # [-] std of each φ component around its type's mean (the scenes' draws)
    type_probs: tuple[float, ...] = (0.5, 0.5)  # [-] prior probability of each type
    prior_mean: tuple[float, float, float] = (0.35, 0.45, 0.25)  # φ̂ of prior "gaussian", between the types
    # diagonal of Σ^½ of prior "gaussian". Wide on φ2 (safety), narrow on φ1, φ3:
    # the paper estimates the safety weight, the one feature the ego's motion can
    # reveal; a wide φ1 prior would make most of the information plan-independent.
    prior_std: tuple[float, float, float] = (0.05, 0.2, 0.05)
    resample_threshold: float = 0.5  # resample when ESS < threshold * M
    jitter_std: float = 0.02  # std of the jitter added on resampling
    # The filter's transition, the hazard of a switch: each step (dt) a driver's φ is
    # redrawn from the prior (with prior "types", its type from type_probs) with this
    # probability, else kept. 0 = φ constant. Prior "gaussian": 0.05, because it has
    # no type to jump to and jitter alone moves a narrowed cloud by ~0.005 per step
    # (B.2's switch went unseen); at 0.03 A.1 merged behind the last vehicle, at 0.04
    # B.2's φ̂₂ fell by 0.19 within 1 s of the switch, at 0.05 by 0.30
    # (docs/scenarios.md). Prior "types" wants ten times less (0.005; the types
    # keep their particles, and the evidence moves the mass between them).
    switch_rate: float = 0.05
    # p_k inside p̂_k(φ) in the update: "uniform" (1/K) or "predictor" (the
    # prediction's own p_k). A predictor's p_k that already follows the observed
    # speed (glk_speed: 0.96 on 'hold' while a driver holds) makes p̂_k the same
    # for every φ, and the update learns nothing from what the driver does.
    mode_prior: Literal["uniform", "predictor"] = "uniform"
    # [-] particles are kept in [lo, hi]^D (a negative weight would reward collisions)
    phi_bounds: tuple[float, float] = (0.0, 1.0)
    # [m] bumper gap: a mode that brings an agent closer than this to the agent ahead
    # of it in its lane (or closer than it is now) is one it cannot choose, and is
    # left out of p̂_k(φ); None: every mode counts. Without it a driver braking for
    # its leader reads as yielding to the ego (A.2's aggressive trailing driver,
    # behind the yielding middle one, rose to φ̂₂ 0.72).
    leader_gap: Optional[float] = 2.0
    # the belief's observation model: "speed_modes" (a glk_speed predictor of its own
    # with the accelerations and speed std below; its modes resolve the ±0.5 m/s²
    # steps the reward drivers take, which the planner's ±1.5 m/s² modes read as
    # holding), "prediction" (the planner's prediction and its mode likelihoods) or
    # "driver" (the drivers' own reward model, the one the lane-change scenes'
    # drivers act on: a Boltzmann choice among its candidate accelerations, scored
    # on each agent's observed speed; the model's settings in ``driver``)
    observation: Literal["speed_modes", "driver", "prediction"] = "speed_modes"
    # the update's own reward model (observations "speed_modes", "prediction"); unset
    # fields are the planner's
    update_model: UpdateModel = field(default_factory=UpdateModel)
    driver: DriverConfig = field(default_factory=DriverConfig)
    # λ of observation "driver" [1/reward]: P(a | φ) ∝ exp(λ φᵀ F_a) over the candidates
    driver_rationality: float = 10.0
    # [-] with observation "driver", the share of the predictor's own p_k in the planner's
    # per-candidate mode probabilities (runner/driver_modes.py): 0.05 keeps a mode the
    # predictor gives 0.4 or more above the safety layer's prob_floor (0.02) however sure
    # the belief is
    driver_prediction_share: float = 0.05
    observation_accelerations: tuple[float, ...] = (-1.5, -0.5, 0.0, 0.5, 1.5)
    # [m/s] std of the observed speed about a mode's or candidate's (observations
    # "speed_modes" and "driver")
    observation_speed_sigma: float = 0.02

    def check(self, path: str) -> None:
        _positive(path, "num_particles", self.num_particles)
        for i, v in enumerate(self.prior_std):
            _positive(path, f"prior_std[{i}]", v)
        if not 0.0 <= self.resample_threshold <= 1.0:
            raise ConfigError(f"{path}.resample_threshold: expected a value in [0, 1], got {self.resample_threshold}")
        _non_negative(path, "jitter_std", self.jitter_std)
        if not 0.0 <= self.switch_rate < 1.0:
            raise ConfigError(f"{path}.switch_rate: expected a value in [0, 1), got {self.switch_rate}")
        if self.mode_prior not in ("uniform", "predictor"):
            raise ConfigError(f"{path}.mode_prior: expected 'uniform' or 'predictor', got {self.mode_prior!r}")
        lo, hi = self.phi_bounds
        if not lo < hi:
            raise ConfigError(f"{path}.phi_bounds: expected lo < hi, got {self.phi_bounds}")
        for i, v in enumerate(self.prior_mean):
            if not lo <= v <= hi:
                raise ConfigError(f"{path}.prior_mean[{i}]: expected a value within phi_bounds {self.phi_bounds}, "
                                  f"got {v}")
        if self.leader_gap is not None:
            _non_negative(path, "leader_gap", self.leader_gap)
        _positive(path, "driver_rationality", self.driver_rationality)
        if self.observation == "driver" and self.update_model != UpdateModel():
            raise ConfigError(f"{path}.update_model: observation 'driver' scores the drivers' own model, which "
                              f"update_model does not change; got {self.update_model}")
        if not 0.0 <= self.driver_prediction_share <= 1.0:
            raise ConfigError(f"{path}.driver_prediction_share: expected a value in [0, 1], "
                              f"got {self.driver_prediction_share}")
        self._check_types(path)
        acc = self.observation_accelerations
        if not 2 <= len(acc) < 50 or any(b <= a for a, b in zip(acc, acc[1:])):
            # < 50: the observer's mode floor (0.02) must stay below 1 / K
            raise ConfigError(f"{path}.observation_accelerations: expected 2 to 49 ascending distinct values, got {acc}")
        _positive(path, "observation_speed_sigma", self.observation_speed_sigma)

    def _check_types(self, path: str) -> None:
        C = len(self.type_means)
        if C < 1:
            raise ConfigError(f"{path}.type_means: expected at least one type, got none")
        lo, hi = self.phi_bounds
        for c, m in enumerate(self.type_means):
            if not all(lo <= v <= hi for v in m):
                raise ConfigError(f"{path}.type_means[{c}]: expected values within phi_bounds {self.phi_bounds}, got {m}")
        _positive(path, "type_std", self.type_std)
        if len(self.type_probs) != C:
            raise ConfigError(f"{path}.type_probs: expected {C} values (one per type_means), got {len(self.type_probs)}")
        if any(not p > 0 for p in self.type_probs) or abs(sum(self.type_probs) - 1.0) > 1e-6:
            raise ConfigError(f"{path}.type_probs: expected positive values summing to 1, got {self.type_probs}")
        if self.prior == "types" and self.num_particles % C:
            raise ConfigError(f"{path}.num_particles: expected a multiple of the {C} types with prior 'types', "
                              f"got {self.num_particles}")


@dataclass(frozen=True)
class ChanceConfig(CheckedConfig):
    """CC-MPC chance constraints (DESIGN.md Baselines, after Ren et al. 2023).

    Per agent, mode, step and pair of footprint circles (one on the ego, one on
    the agent mode): a^T (p^e - μ_k) >= r_safe + Φ^-1(1 - ε_k) |C_k^½ a|, a the
    unit vector from the agent circle to the ego circle; ε_k = epsilon for every
    mode, so that the budget Σ_k p_k ε_k = epsilon holds per circle pair (per
    pair of bodies at most circles² times that, see torchprobe.chance).
    """

    epsilon: float = 0.05  # total collision-risk budget per agent and step
    # Each body is covered by `circles` circles along its heading, spread over
    # `length`; r_safe is the least distance between two vehicles' circle centres
    # (an agent standing still, heading unknown, gets one circle covering its body).
    # 2 circles of radius 1.625 m cover a 5 x 2 m car (corner at 1.60 m from its
    # circle's centre), so r_safe = 3.25 m keeps the bodies apart; a car in the
    # next lane (4 m) leaves 0.75 m for the uncertainty. With one point per
    # vehicle (circles 1, r_safe 3 m, the previous default) the ego turned its
    # nose into a car passing beside it, centres 4.5 m apart (Monte Carlo lane
    # change, seed 3: a collision at 2.1 s).
    r_safe: float = 3.25  # [m]
    circles: int = 2  # circles per body (1: the centre point only)
    length: float = 5.0  # [m] body length the circles are spread over (highway-env's Vehicle.LENGTH)
    width: float = 2.0  # [m] body width: sizes the cover of an agent standing still (heading unknown)
    penalty: float = 10.0  # ρ of the augmented Lagrangian [1/m²]
    multiplier_every: int = 5  # Adam iterations between multiplier updates

    def check(self, path: str) -> None:
        if not 0.0 < self.epsilon < 1.0:
            raise ConfigError(f"{path}.epsilon: expected a value in (0, 1), got {self.epsilon}")
        _non_negative(path, "r_safe", self.r_safe)
        _positive(path, "penalty", self.penalty)
        if not isinstance(self.circles, int) or isinstance(self.circles, bool) or self.circles < 1:
            raise ConfigError(f"{path}.circles: expected an integer >= 1, got {self.circles!r}")
        _positive(path, "length", self.length)
        _positive(path, "width", self.width)
        _positive(path, "multiplier_every", self.multiplier_every)


@dataclass(frozen=True)
class SafetyConfig(CheckedConfig):
    """The safety layer under every planner (DESIGN.md, Safety layer).

    Three parts, each over every agent mode whose probability is at least
    ``prob_floor``: a footprint term in the solve (the ego's and the agents'
    bodies covered by ``circles`` circles each; its cost grows without bound as
    the covers touch), a terminal condition (at the horizon's end the ego can
    still stop, braking at its bound, behind every mode ahead of it: RSS's
    longitudinal distance with no response time), and a final check of the
    returned plan (exact oriented boxes along the horizon, and the terminal
    condition). Where no solved plan passes, the planner drives at a constant
    acceleration: the first of gentle braking, holding the speed, braking at the bound
    and clearing ahead that passes, straight ahead and then steered back to the road's
    heading or beyond it (:func:`torchprobe.planner.escape_plan`).
    """

    enabled: bool = True
    prob_floor: float = 0.02  # [-] modes less likely than this are not guarded against
    length: float = 5.0  # [m] body length of the ego and the agents (highway-env's Vehicle.LENGTH)
    width: float = 2.0  # [m] body width
    # circles per body in the solve's cover (each covers a 1/circles slice of the box).
    # 3: 0.3 m beyond the box's sides instead of 2's 0.6 m. With 2, the covers of a
    # car nosing in beside another overlapped 1.2 m wider than the bodies, the ego
    # could not show itself to the driver it probed, and scene A.1 merged behind
    # the defensive car instead of in front of it (seed 0; the five scenes measured)
    circles: int = 3
    # [m] the footprint cost is zero while the covers are this far apart: a car in
    # the next lane (centres 4 m apart) leaves them 0.8 m, so it costs nothing
    clearance: float = 0.5
    weight: float = 10.0  # weight of the footprint term in the objective
    terminal: bool = True  # the RSS terminal condition (in the solve and in the check)
    leader_brake: float = 5.0  # [m/s²] b_max: the braking the front car is assumed capable of
    # [m] a mode counts as ahead in the ego's lane when the bodies overlap sideways
    # within this (so a car ahead in the next lane does not)
    lateral_margin: float = 0.3
    check_margin: float = 0.0  # [m] the final check grows every body by this on each side
    # [s] a mode that would run into the ego from behind (behind it, heading the same
    # way within 60°) is guarded only this far into the horizon: after its response
    # time the follower keeps its distance (RSS's rule for the rear car). Without it a
    # follower's constant-acceleration "close up" mode forbids every merge in front of
    # it (A.1: the ego merged behind the defensive trailing car it had probed)
    follower_response: float = 1.0

    def check(self, path: str) -> None:
        if not 0.0 <= self.prob_floor < 1.0:
            raise ConfigError(f"{path}.prob_floor: expected a value in [0, 1), got {self.prob_floor}")
        _positive(path, "length", self.length)
        _positive(path, "width", self.width)
        if not isinstance(self.circles, int) or isinstance(self.circles, bool) or self.circles < 1:
            raise ConfigError(f"{path}.circles: expected an integer >= 1, got {self.circles!r}")
        _positive(path, "clearance", self.clearance)
        _positive(path, "weight", self.weight)
        _positive(path, "leader_brake", self.leader_brake)
        _non_negative(path, "lateral_margin", self.lateral_margin)
        _non_negative(path, "check_margin", self.check_margin)
        _non_negative(path, "follower_response", self.follower_response)


# the initial guesses planner/guesses.py builds
PLANNER_GUESSES = ("warm", "reference", "coast", "brake", "accelerate", "left", "right")


@dataclass(frozen=True)
class PlannerConfig(CheckedConfig):
    """Adam MPC on the control sequence (DESIGN.md items 10-11).

    ``name`` picks one of the three planners that share this code path:
    probing (α3 > 0), no_probing (α3 forced to 0), cc_mpc (utility plus chance
    constraints; barrier and probing off).
    """

    name: Literal["probing", "no_probing", "cc_mpc"] = "probing"
    iterations: int = 30  # Adam iteration budget per replanning step
    lr: float = 0.15  # Adam step size on the squashed controls
    # Adam's decay rates (β1, β2). β1 0.7 ends a third closer to IPOPT's optimum within 30
    # iterations, but the five scenes' merges were tuned with 0.9 and come later with it
    # (docs/performance.md)
    betas: tuple[float, float] = (0.9, 0.999)
    tol: float = 1e-4  # early stop: relative objective decrease below tol ...
    patience: int = 3  # ... for this many consecutive iterations
    accel_bounds: tuple[float, float] = (-5.0, 3.0)  # [m/s²]
    yaw_rate_bounds: tuple[float, float] = (-0.5, 0.5)  # [rad/s]
    # initial guesses solved side by side (planner/guesses.py). "reference" halves the
    # objective gap to IPOPT from a cold start, but with it the intersection's Monte Carlo
    # collided once (the escape stopped the ego in a lane a car was turning into; see
    # docs/performance.md): not the default
    guesses: tuple[str, ...] = ("warm", "coast", "brake", "accelerate")
    fallback_decel: float = 3.0  # [m/s²] braking of the safe fallback plan
    compile: bool = False  # torch.compile the Adam step (eager stays the reference)
    # torchprobe.native's C++ kernels, and for probing / no_probing the whole Adam solve in one
    # call (planner/native_solve.py): auto takes native on the CPU where it builds, else torch
    # (one warning); torch is the autograd reference
    backend: Literal["auto", "native", "torch"] = "auto"
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    chance: ChanceConfig = field(default_factory=ChanceConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def check(self, path: str) -> None:
        _positive(path, "iterations", self.iterations)
        _positive(path, "lr", self.lr)
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"{path}.betas: expected two decay rates in [0, 1), got {list(self.betas)}")
        _non_negative(path, "tol", self.tol)
        _positive(path, "patience", self.patience)
        _positive(path, "fallback_decel", self.fallback_decel)
        for name in ("accel_bounds", "yaw_rate_bounds"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"{path}.{name}: expected low < high, got {[lo, hi]}")
        if self.objective.turn_speed > 0 and not self.yaw_rate_bounds[0] <= 0 <= self.yaw_rate_bounds[1]:
            raise ConfigError(f"{path}.yaw_rate_bounds: with objective.turn_speed > 0 the bounds must contain 0 "
                              f"(a standstill turns at 0 rad/s), got {list(self.yaw_rate_bounds)}")
        if self.safety.enabled and not self.accel_bounds[0] < 0:
            raise ConfigError(f"{path}.accel_bounds: the safety layer needs a braking bound below 0 m/s², got "
                              f"{list(self.accel_bounds)}")
        if not self.guesses:
            raise ConfigError(f"{path}.guesses: expected at least one initial guess")
        known = PLANNER_GUESSES
        for g in self.guesses:
            if g not in known:
                hint = difflib.get_close_matches(g, known, n=1)
                extra = f" (did you mean {hint[0]!r}?)" if hint else ""
                raise ConfigError(f"{path}.guesses: unknown guess {g!r}{extra}; known: {', '.join(known)}")

    def effective_objective(self) -> ObjectiveConfig:
        """The objective weights this planner actually uses."""
        if self.name == "no_probing":
            return dataclasses.replace(self.objective, alpha3=0.0)
        if self.name == "cc_mpc":
            return dataclasses.replace(self.objective, alpha2=0.0, alpha3=0.0)
        return self.objective


@dataclass(frozen=True)
class DemoConfig(CheckedConfig):
    """The main job for now: score candidate plans on a synthetic merge scene."""

    seed: int = 0
    device: str = "cpu"
    dtype: Literal["float32", "float64"] = "float32"
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    belief: BeliefConfig = field(default_factory=BeliefConfig)

    def check(self, path: str) -> None:
        pass


# --------------------------------------------------------------------------- loading


def _positive(path: str, name: str, v) -> None:
    if not v > 0:
        raise ConfigError(f"{path}.{name}: expected a value > 0, got {v}")


def _non_negative(path: str, name: str, v) -> None:
    if not v >= 0:
        raise ConfigError(f"{path}.{name}: expected a value >= 0, got {v}")


def _coerce(path: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping for {tp.__name__}, got {type(value).__name__} {value!r}")
        return from_dict(tp, value, path)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            hint = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ConfigError(f"{path}: expected one of {list(allowed)}, got {value!r}{extra}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            out = tuple(_coerce(f"{path}[{i}]", args[0], v) for i, v in enumerate(value))
        else:
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}: {list(value)}")
            out = tuple(_coerce(f"{path}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
        # the same object when nothing changed, so that a checked config is not rebuilt
        same = isinstance(value, tuple) and all(a is b for a, b in zip(out, value))
        return value if same else out
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(path, a, value)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{path}: cannot accept {value!r}")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {type(value).__name__} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{path}: expected an integer, got {type(value).__name__} {value!r}")
        return value if type(value) is int else int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{path}: expected a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value}")
        return value if type(value) is float else float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported field type {tp!r}")


def from_dict(cls, data: Mapping[str, Any], path: str = "config"):
    """Build the frozen dataclass ``cls`` from a nested mapping, strictly.

    Missing keys take the dataclass default; unknown keys, wrong types and
    out-of-range values raise :class:`ConfigError` naming ``path.key``.
    """
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            hint = difflib.get_close_matches(str(key), names, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ConfigError(f"{path}.{key}: unknown key{extra}; known keys: {', '.join(names)}")
        kwargs[key] = _coerce(f"{path}.{key}", hints[key], value)
    token = _PATH.set(path)
    try:
        obj = cls(**kwargs)
    finally:
        _PATH.reset(token)
    if not isinstance(obj, CheckedConfig):  # a plain dataclass: its check is run here
        check = getattr(obj, "check", None)
        if check is not None:
            check(path)
    return obj


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples as lists) of a config dataclass, YAML-ready."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    cur = data
    for k in keys[:-1]:
        nxt = cur.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {dotted!r}: {k!r} is not a section")
        cur = nxt
    cur[keys[-1]] = value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key.sub=value`` strings (values parsed as YAML) to a nested dict."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        _set_dotted(data, key.strip(), safe_load(raw, f"override {item!r}"))
    return data


def load_config(cls, source: str | Path | Mapping | None = None, overrides: list[str] | None = None):
    """Load ``cls`` from a YAML file (or mapping, or None for the embedded defaults),
    apply ``KEY=VALUE`` overrides, and validate strictly."""
    if source is None:
        data: dict = {}
    elif isinstance(source, Mapping):
        data = dict(source)
    else:
        data = read_yaml_file(source) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    data = _deep_copy(data)
    apply_overrides(data, overrides or [])
    return from_dict(cls, data)


def _deep_copy(d):
    if isinstance(d, Mapping):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d
