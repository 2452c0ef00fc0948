"""The intersection scene's frozen config and its presets (fixed layout, Monte Carlo)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Optional

import numpy as np

from highway_env.vehicle.kinematics import Vehicle

from ...config import ConfigError
from ..scene_config import SceneConfigMixin, check_finite_fields
from .road import APPROACHES, APPROACH_LENGTH, EGO_APPROACH, REGULATIONS, TURNS, _REMOVE_BEFORE_END


def _str_tuple(name: str, value, allowed) -> tuple[str, ...]:
    if isinstance(value, str):
        raise ConfigError(f"{name}: expected a sequence of names, got the string {value!r}")
    t = tuple(str(v) for v in value)
    bad = [v for v in t if v not in allowed]
    if bad:
        raise ConfigError(f"{name}: unknown {bad}; expected each of {sorted(allowed)}")
    return t


def _pair(name: str, value) -> tuple[float, float]:
    try:
        t = tuple(float(v) for v in value)
    except TypeError:
        raise ConfigError(f"{name}: expected 2 numbers, got {value!r}") from None
    if len(t) != 2 or not all(np.isfinite(t)) or not t[0] < t[1]:
        raise ConfigError(f"{name}: expected (low, high) with low < high, got {value!r}")
    return t


@dataclass(frozen=True)
class IntersectionRandomization:
    """Monte Carlo spawns, speeds, routes and IDM exponents, drawn at every reset from the env's seeded RNG."""

    position_jitter: float = 5.0  # [m] half-width of a uniform offset added to every initial s (agents, and the ego if jitter_ego)
    speed_jitter: float = 1.0  # [m/s] half-width of a uniform offset added to every initial speed
    turn_probabilities: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)  # [-] P(straight, left, right), per agent
    delta_range: tuple[float, float] = (3.5, 4.5)  # [-] IDM exponent drawn uniformly per agent (highway-env's randomize_behavior)
    jitter_ego: bool = True  # also jitter the ego's initial s and speed

    def __post_init__(self):
        check_finite_fields(self, "randomization.")
        for name in ("position_jitter", "speed_jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"randomization.{name}: must be a finite number >= 0, got {v!r}")
        try:
            p = tuple(float(v) for v in self.turn_probabilities)
        except TypeError:
            raise ConfigError(f"randomization.turn_probabilities: expected 3 numbers, got "
                              f"{self.turn_probabilities!r}") from None
        if len(p) != 3 or any(not np.isfinite(v) or v < 0 for v in p) or abs(sum(p) - 1.0) > 1e-6:
            raise ConfigError(f"randomization.turn_probabilities: expected 3 probabilities "
                              f"(straight, left, right) >= 0 summing to 1, got {self.turn_probabilities!r}")
        object.__setattr__(self, "turn_probabilities", p)
        lo, hi = _pair("randomization.delta_range", self.delta_range)
        if lo <= 0:
            raise ConfigError(f"randomization.delta_range: the IDM exponent must be > 0, got {self.delta_range!r}")
        object.__setattr__(self, "delta_range", (lo, hi))


@dataclass(frozen=True)
class IntersectionConfig(SceneConfigMixin):
    """One intersection scene. s is along the approach lane: 0 at its outer end, 100 at the box.

    ``from_dict`` / ``replace`` take a nested mapping for ``randomization``
    (:class:`SceneConfigMixin`).
    """

    _nested: ClassVar[dict[str, type]] = {"randomization": IntersectionRandomization}

    num_agents: int = 7  # N, other vehicles placed at reset (none spawned later)
    agent_approach: tuple[str, ...] = ("west", "west", "east", "east", "north", "north", "south")  # approach of each agent
    agent_s: tuple[float, ...] = (72.0, 48.0, 66.0, 42.0, 70.0, 48.0, 82.0)  # [m] initial position along the approach lane
    agent_speed: tuple[float, ...] = (8.0, 8.0, 8.0, 8.0, 7.0, 7.0, 7.0)  # [m/s] initial speed of each agent
    agent_turn: tuple[str, ...] = ("straight", "right", "straight", "left", "straight", "left", "right")  # route of each agent
    idm_delta: float = 4.0  # [-] IDM exponent of every agent (MC: drawn from randomization.delta_range instead)
    ego_s: float = 60.0  # [m] the ego's initial position along the south approach lane
    ego_speed: float = 7.0  # [m/s] the ego's initial speed
    ego_turn: str = "straight"  # the ego's route: "straight" (north exit), "left" (west) or "right" (east)
    route_speed: float = 8.5  # [m/s] desired speed along the route (the planner's reference; lanes allow 10)
    exit_distance: float = 25.0  # [m] crossed: on the exit lane at least this far along it (highway-env: 25)
    regulation: str = "gap_acceptance"  # right-of-way rules of the agents: "gap_acceptance" or "highway-env" (IntersectionRoad)
    regulation_frequency: int = 5  # [Hz] right-of-way checks per second (highway-env: 2); divides simulation_frequency
    conflict_horizon: float = 4.0  # [s] constant-speed prediction horizon of the checks (highway-env: 3)
    gap_speed: float = 8.0  # [m/s] "gap_acceptance": least speed at which a vehicle before the box is predicted
    # [s] episode length; must be a whole number of control steps. 30, not 20: success is
    # "leaves the intersection without collision", and the limit is there to end deadlocks.
    # At 20 s, 18 of 50 Monte Carlo episodes of the probing planner timed out; allowed 40 s,
    # 17 of those 18 crossed, without collision, at 20.1-25.8 s (the ego queued behind an
    # IDM vehicle that waited at the box for crossing traffic); one still timed out.
    duration: float = 30.0
    simulation_frequency: int = 20  # [Hz] simulator sub-steps per second; a multiple of policy_frequency
    policy_frequency: int = 10  # [Hz] control steps per second
    seed: Optional[int] = None  # seed of the first reset() that gets none (later ones continue its stream)
    randomization: Optional[IntersectionRandomization] = None  # Monte Carlo draws at every reset (scene MC)
    ego_acceleration_range: tuple[float, float] = (-5.0, 5.0)  # [m/s²] action[0] = -1 .. 1 maps onto this
    ego_steering_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)  # [rad] action[1] = -1 .. 1 maps onto this
    ego_speed_range: tuple[float, float] = (0.0, 40.0)  # [m/s] the ego's speed is held here (0: never reverses)
    offroad_terminal: bool = False  # also terminate when the ego leaves the road
    screen_width: int = 600  # [px] rendering
    screen_height: int = 600  # [px] rendering
    scaling: float = 7.15  # [px/m] rendering (highway-env's intersection: 5.5 * 1.3)
    show_trajectories: bool = False  # draw the vehicles' recent trails when rendering

    def __post_init__(self):
        check_finite_fields(self, "")
        n = self.num_agents
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ConfigError(f"num_agents: expected a non-negative integer, got {n!r}")
        for name in ("idm_delta", "ego_s", "ego_speed", "route_speed", "exit_distance", "conflict_horizon",
                     "gap_speed", "duration", "scaling"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ConfigError(f"{name}: expected a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("agent_s", "agent_speed"):
            try:
                value = tuple(float(v) for v in getattr(self, name))
            except TypeError:
                raise ConfigError(f"{name}: expected {n} numbers, got {getattr(self, name)!r}") from None
            if len(value) != n:
                raise ConfigError(f"{name}: expected {n} entries (num_agents), got {len(value)}")
            if not all(np.isfinite(value)):
                raise ConfigError(f"{name}: expected finite numbers, got {value}")
            object.__setattr__(self, name, value)
        for name, allowed in (("agent_approach", APPROACHES), ("agent_turn", tuple(TURNS))):
            value = _str_tuple(name, getattr(self, name), allowed)
            if len(value) != n:
                raise ConfigError(f"{name}: expected {n} entries (num_agents), got {len(value)}")
            object.__setattr__(self, name, value)
        if self.ego_turn not in TURNS:
            raise ConfigError(f"ego_turn: expected one of {sorted(TURNS)}, got {self.ego_turn!r}")
        self._check_timing()
        if self.regulation not in REGULATIONS:
            raise ConfigError(f"regulation: expected one of {REGULATIONS}, got {self.regulation!r}")
        f = self.regulation_frequency
        if not isinstance(f, (int, np.integer)) or isinstance(f, bool) or f <= 0 or self.simulation_frequency % f:
            raise ConfigError(f"regulation_frequency: expected a positive integer [Hz] dividing "
                              f"simulation_frequency {self.simulation_frequency}, got {f!r}")
        if not self.conflict_horizon > 0.25:
            raise ConfigError(f"conflict_horizon: must be > 0.25 s (the prediction step), got {self.conflict_horizon!r}")
        if not self.gap_speed >= 0:
            raise ConfigError(f"gap_speed: must be >= 0 [m/s], got {self.gap_speed!r}")
        for name in ("ego_acceleration_range", "ego_steering_range", "ego_speed_range"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        if any(v < 0 for v in self.agent_speed):
            raise ConfigError(f"agent_speed: speeds must be >= 0, got {self.agent_speed}")
        lo, hi = self.ego_speed_range
        if not lo <= self.ego_speed <= hi:
            raise ConfigError(f"ego_speed: {self.ego_speed} m/s outside ego_speed_range {self.ego_speed_range}")
        if not self.route_speed > 0:
            raise ConfigError(f"route_speed: must be > 0 [m/s], got {self.route_speed!r}")
        if not 0 <= self.exit_distance <= APPROACH_LENGTH - _REMOVE_BEFORE_END:
            raise ConfigError(f"exit_distance: expected 0 .. {APPROACH_LENGTH - _REMOVE_BEFORE_END} m "
                              f"(vehicles are removed past that), got {self.exit_distance!r}")
        if not self.idm_delta > 0:
            raise ConfigError(f"idm_delta: the IDM exponent must be > 0, got {self.idm_delta!r}")
        # spawns inside the approach lanes, and apart on a shared approach even after jitter
        self._check_nested()
        r = self.randomization
        jitter = r.position_jitter if r is not None else 0.0
        ego_jitter = jitter if (r is not None and r.jitter_ego) else 0.0
        spawns = [("ego_s", EGO_APPROACH, float(self.ego_s), ego_jitter)]
        spawns += [(f"agent_s[{i}]", a, s, jitter) for i, (a, s) in enumerate(zip(self.agent_approach, self.agent_s))]
        for name, _, s, j in spawns:
            if not (Vehicle.LENGTH / 2 <= s - j and s + j <= APPROACH_LENGTH):
                raise ConfigError(f"{name}: {s} m (± {j} m jitter) is not on the approach lane "
                                  f"[{Vehicle.LENGTH / 2}, {APPROACH_LENGTH}] m")
        min_gap = Vehicle.LENGTH + 1.0
        for i, (na, aa, sa, ja) in enumerate(spawns):
            for nb, ab, sb, jb in spawns[i + 1:]:
                if aa == ab and abs(sa - sb) - ja - jb < min_gap:
                    raise ConfigError(f"{nb}: {sb} m is less than {min_gap} m (+ jitter) from {na} = {sa} m "
                                      f"on the {aa} approach")


#: The fixed scene (the module docstring's layout).
INTERSECTION_FIXED = IntersectionConfig()
#: Monte Carlo: the fixed layout jittered, turns and IDM exponents drawn at every reset.
INTERSECTION_MC = IntersectionConfig(randomization=IntersectionRandomization())

#: Preset scenes by canonical name.
SCENES: dict[str, IntersectionConfig] = {"fixed": INTERSECTION_FIXED, "MC": INTERSECTION_MC}


def scene_name(name: str) -> str:
    """Canonical scene name: 'fixed', 'intersection', 'intersection_fixed' -> 'fixed';
    'mc', 'intersection-mc', 'Intersection_MC' -> 'MC'."""
    key = str(name).strip().lower().replace("-", "_").replace(".", "_")
    if key.startswith("intersection"):
        key = key[len("intersection"):].lstrip("_") or "fixed"
    key = {"fixed": "fixed", "mc": "MC"}.get(key, key)
    if key not in SCENES:
        raise KeyError(f"unknown intersection scene {name!r}; known: {sorted(SCENES)}")
    return key


def intersection_scene(name: str = "fixed", **overrides) -> IntersectionConfig:
    """Preset config by name (see :func:`scene_name`), with fields overridden."""
    cfg = SCENES[scene_name(name)]
    return cfg.replace(**overrides) if overrides else cfg
