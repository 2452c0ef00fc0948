"""Unsignalised four-way intersection (paper Sec. V-E) as a highway-env scene.

The road network is highway-env's own intersection (``IntersectionEnv._make_road``
of highway-env 1.12: four 100 m approach lanes, right / straight / left lanes
through the box, four 100 m exit lanes, lanes 4 m wide, speed limit 10 m/s;
the horizontal road has the right of way). Node names: ``o<k>`` outer, ``ir<k>``
/ ``il<k>`` inner ends, k = 0 south, 1 west, 2 north, 3 east (highway-env's y
points down the screen, so "south" is +y, drawn at the bottom)::

                     north (k=2)
                       |  |
            west  -----+  +-----  east (k=3)
            (k=1) -----+  +-----
                       |  |
                     south (k=0): the ego drives up (heading -π/2)

The ego starts on the south approach and follows a route (``ego_turn``:
"straight" to the north exit, "left" to the west, "right" to the east) under
continuous [acceleration, steering] control on highway-env's kinematic bicycle
(no tyre model). Exactly ``num_agents`` (N = 7) other vehicles are placed at
reset, each an :class:`IntersectionIDMVehicle` (highway-env's IDM with a
planned route through the intersection), yielding by highway-env's
``RegulatedRoad`` priority rules (:class:`IntersectionRoad`; by default with
the ``"gap_acceptance"`` fixes, checked at 5 Hz over 4 s: with highway-env's
own rules, 2 Hz over 3 s, the agents crash into each other within 15 s in
about three Monte Carlo episodes out of four, with these in about one in 50).
Nobody is spawned later; a vehicle that
reaches the last 20 m of its exit lane is removed (highway-env's rule) and its
``info`` row turns NaN with ``agent_present`` False.

Default layout (``INTERSECTION_FIXED``; s is the distance along the approach
lane from its outer end, the box starts at s = 100)::

    agent  approach  s [m]  speed  turn
      0    west       72    8.0    straight   crosses ahead of the ego
      1    west       48    8.0    right
      2    east       66    8.0    straight   crosses the ego's path
      3    east       42    8.0    left
      4    north      70    7.0    straight   oncoming
      5    north      48    7.0    left       turns across the ego's path
      6    south      82    7.0    right      ahead of the ego
     ego   south      60    7.0    straight

``MC``: every s and speed jittered, the agents' turns and IDM exponents drawn,
all from the reset seed.

Time is counted in integer control steps (10 Hz); each step runs
``simulation_frequency / policy_frequency`` simulator sub-steps (20 Hz: 2).
The episode terminates when the ego crashes or has crossed (is on its exit
lane at least ``exit_distance`` along it, as highway-env's ``has_arrived``),
and is truncated after ``duration_steps`` steps.

Isolation: highway-env's own ``IntersectionEnv._make_vehicles`` sets
``IDMVehicle.DISTANCE_WANTED`` / ``COMFORT_ACC_MAX`` / ``COMFORT_ACC_MIN`` for
the whole process. This env never calls it: its vehicles are an IDMVehicle
subclass whose tuning constants are its own class attributes, and the IDM
class attributes are saved and restored around the scene construction anyway.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Iterator, Optional

import numpy as np
from gymnasium import spaces

from highway_env import utils as he_utils
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.intersection_env import IntersectionEnv as _HighwayIntersectionEnv
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from ..config import ConfigError
from .observe import vehicle_state
from .scene_config import SceneConfigMixin, check_finite_fields
from .scene_env import SceneEnv
from .lane_change import EgoVehicle

#: Approach names, indexed by highway-env's corner number k (nodes o<k>, ir<k>, il<k>).
APPROACHES = ("south", "west", "north", "east")
#: Turn names and the corner offset of the exit they lead to.
TURNS = {"straight": 2, "left": 1, "right": 3}
#: Approach (and exit) lane length of highway-env's intersection [m].
APPROACH_LENGTH = 100.0
#: Lane width [m].
LANE_WIDTH = float(AbstractLane.DEFAULT_WIDTH)
#: Half the side of the square box where the lanes cross [m]: the approach lanes end
#: this far from the centre (highway-env's outer_distance = right-turn radius + half a lane).
BOX_HALF_SIZE = LANE_WIDTH + 5.0 + LANE_WIDTH / 2
#: The ego's approach.
EGO_APPROACH = "south"
#: Highway-env removes a vehicle this far before the end of its exit lane [m] (4 lengths).
_REMOVE_BEFORE_END = 4 * Vehicle.LENGTH
#: Bound of the observation box on x and y [m].
_POSITION_BOUND = 1e6
#: Right-of-way rules of the agents (see :class:`IntersectionRoad`).
REGULATIONS = ("highway-env", "gap_acceptance")
#: The IDMVehicle class attributes highway-env's intersection env overwrites.
_IDM_PROCESS_ATTRS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")


def _corner(approach: str) -> int:
    return APPROACHES.index(approach)


def exit_corner(approach: str, turn: str) -> int:
    """Corner number of the exit reached from ``approach`` by ``turn``."""
    return (_corner(approach) + TURNS[turn]) % 4


def route_lane_indices(approach: str, turn: str) -> tuple[tuple[str, str, int], ...]:
    """The three lanes of a route: approach, inside the box, exit."""
    k, e = _corner(approach), exit_corner(approach, turn)
    return ((f"o{k}", f"ir{k}", 0), (f"ir{k}", f"il{e}", 0), (f"il{e}", f"o{e}", 0))


@contextlib.contextmanager
def preserve_idm_class_attributes() -> Iterator[None]:
    """Restore IDMVehicle's process-wide tuning (DISTANCE_WANTED, COMFORT_ACC_MAX,
    COMFORT_ACC_MIN) on exit, whatever highway-env code ran inside."""
    saved = {name: IDMVehicle.__dict__[name] for name in _IDM_PROCESS_ATTRS if name in IDMVehicle.__dict__}
    try:
        yield
    finally:
        for name in _IDM_PROCESS_ATTRS:
            if name in saved:
                setattr(IDMVehicle, name, saved[name])
            elif name in IDMVehicle.__dict__:
                delattr(IDMVehicle, name)


# --------------------------------------------------------------------------- config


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


# --------------------------------------------------------------------------- vehicles


class LaneLocator:
    """``RoadNetwork.get_closest_lane_index`` for a fixed network, faster.

    highway-env calls it for every vehicle at every sub-step, looping over all
    20 lanes through numpy scalar calls (about half the cost of a step). This
    evaluates the same weighted distance (``AbstractLane.distance_with_heading``)
    of straight and circular lanes with plain float arithmetic, then
    re-evaluates the near-minimal candidates (within 1e-6) with highway-env's
    own code, so the chosen index (first minimum in network order) is
    highway-env's. Lanes of other types are always evaluated with highway-env's code.
    """

    TOLERANCE = 1e-6

    def __init__(self, network) -> None:
        from highway_env.road.lane import CircularLane, StraightLane

        self.network = network
        self.indexes, self.lanes, self._params = [], [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
                    if type(lane) is StraightLane:
                        self._params.append((0, float(lane.start[0]), float(lane.start[1]), float(lane.direction[0]),
                                             float(lane.direction[1]), float(lane.length), float(lane.heading)))
                    elif type(lane) is CircularLane:
                        self._params.append((1, float(lane.center[0]), float(lane.center[1]), float(lane.radius),
                                             float(lane.start_phase), float(lane.direction), float(lane.length)))
                    else:
                        self._params.append(None)

    def distances(self, position, heading: float) -> list:
        """Distance_with_heading of every lane (to rounding); None for other lane types."""
        px, py, h = float(position[0]), float(position[1]), float(heading)
        pi, two_pi = math.pi, 2.0 * math.pi
        out = []
        for p in self._params:
            if p is None:
                out.append(None)
            elif p[0] == 0:
                _, sx, sy, ux, uy, length, lane_h = p
                dx, dy = px - sx, py - sy
                s = dx * ux + dy * uy
                r = dy * ux - dx * uy
                ang = abs((h - lane_h + pi) % two_pi - pi)
                out.append(abs(r) + max(s - length, 0.0) + max(-s, 0.0) + ang)
            else:
                _, cx, cy, radius, phase, direction, length = p
                dx, dy = px - cx, py - cy
                phi = phase + ((math.atan2(dy, dx) - phase + pi) % two_pi - pi)
                s = direction * (phi - phase) * radius
                r = direction * (radius - math.hypot(dx, dy))
                lane_h = direction * s / radius + phase + pi / 2 * direction
                ang = abs((h - lane_h + pi) % two_pi - pi)
                out.append(abs(r) + max(s - length, 0.0) + max(-s, 0.0) + ang)
        return out

    def closest(self, position, heading):
        """The index highway-env's ``get_closest_lane_index(position, heading)`` returns."""
        if heading is None:
            return self.network.get_closest_lane_index(position, heading)
        approx = self.distances(position, heading)
        known = [d for d in approx if d is not None]
        best = min(known) if known else math.inf
        cand = [i for i, d in enumerate(approx) if d is None or d <= best + self.TOLERANCE]
        if len(cand) == 1:
            return self.indexes[cand[0]]
        exact = [self.lanes[i].distance_with_heading(position, heading) for i in cand]
        return self.indexes[cand[int(np.argmin(exact))]]


def _fast_state_update(vehicle) -> None:
    """Vehicle.on_state_update with the road's LaneLocator (same lane index)."""
    road = vehicle.road
    if road:
        locator = getattr(road, "torchprobe_lane_locator", None)
        if locator is not None and locator.network is road.network:
            vehicle.lane_index = locator.closest(vehicle.position, vehicle.heading)
        else:
            vehicle.lane_index = road.network.get_closest_lane_index(vehicle.position, vehicle.heading)
        vehicle.lane = road.network.get_lane(vehicle.lane_index)
        if road.record_history:
            vehicle.history.appendleft(vehicle.create_from(vehicle))


class IntersectionIDMVehicle(IDMVehicle):
    """highway-env's IDM + route follower with its own copy of every tuning constant.

    The values are IDMVehicle's (highway-env 1.12) with the intersection's
    DISTANCE_WANTED = 7 m, COMFORT_ACC_MAX = 6 m/s², COMFORT_ACC_MIN = -3 m/s².
    Being class attributes of this subclass, they neither leak into nor depend
    on ``IDMVehicle``'s (which highway-env's own intersection env overwrites).
    """

    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 6.0
    COMFORT_ACC_MIN = -3.0
    DISTANCE_WANTED = 7.0
    TIME_WANTED = 1.5
    DELTA = 4.0
    DELTA_RANGE = [3.5, 4.5]
    POLITENESS = 0.0
    LANE_CHANGE_MIN_ACC_GAIN = 0.2
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
    LANE_CHANGE_DELAY = 1.0
    TAU_ACC = 0.6
    TAU_HEADING = 0.2
    TAU_LATERAL = 0.6
    TAU_PURSUIT = 0.5 * TAU_HEADING
    KP_A = 1 / TAU_ACC
    KP_HEADING = 1 / TAU_HEADING
    KP_LATERAL = 1 / TAU_LATERAL
    MAX_STEERING_ANGLE = np.pi / 3
    DELTA_SPEED = 5

    def on_state_update(self) -> None:
        _fast_state_update(self)


class IntersectionEgo(EgoVehicle):
    """The kinematic ego (speed held in its range), with a copy-free conflict prediction.

    highway-env's ``RegulatedRoad`` asks every vehicle pair for a constant-speed
    prediction twice a second; the stock ``Vehicle`` version deep-copies the
    vehicle (and with it the whole road). This integrates the same model (same
    operations, same results) on local variables instead. The lane search
    after each step uses the road's :class:`LaneLocator`.
    """

    def on_state_update(self) -> None:
        _fast_state_update(self)

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        if self.prediction_type == "zero_steering":
            steering = 0.0
        elif self.prediction_type == "constant_steering":
            steering = float(self.action["steering"])
        else:
            raise ValueError("Unknown predition type")
        dts = np.diff(np.concatenate(([0.0], times)))
        position = np.array(self.position, dtype=np.float64)
        heading, speed = self.heading, self.speed
        crashed = self.crashed
        impact = None if self.impact is None else np.array(self.impact)
        positions, headings = [], []
        for dt in dts:
            # Vehicle.clip_actions and EgoVehicle.step on a copy with {acceleration: 0, steering}
            delta, accel = (0.0, -1.0 * speed) if crashed else (steering, 0.0)
            if not crashed:
                accel = float(np.clip(accel, (self.MIN_SPEED - speed) / dt, (self.MAX_SPEED - speed) / dt))
            if speed > self.MAX_SPEED:
                accel = min(accel, 1.0 * (self.MAX_SPEED - speed))
            elif speed < self.MIN_SPEED:
                accel = max(accel, 1.0 * (self.MIN_SPEED - speed))
            beta = np.arctan(1 / 2 * np.tan(delta))
            position = position + speed * np.array([np.cos(heading + beta), np.sin(heading + beta)]) * dt
            if impact is not None:
                position = position + impact
                crashed, impact = True, None
            heading += speed * np.sin(beta) / (self.LENGTH / 2) * dt
            speed += accel * dt
            positions.append(position.copy())
            headings.append(heading)
        return positions, headings


class IntersectionRoad(RegulatedRoad):
    """highway-env's ``RegulatedRoad`` (right-of-way by lane priority: a vehicle in
    conflict with a higher-priority one gets target speed 0 until the next check),
    with its settings per instance and two regulations:

    ``"highway-env"``: highway-env's rules exactly (checks at 2 Hz, 3 s
    constant-speed predictions, 0.25 s apart; a pair is in conflict where the
    1.5-length bodies overlap at a common time, tested only where the centres are
    within one vehicle length).

    ``"gap_acceptance"``: the same, except that (a) the centre pre-check uses
    the reach of the 1.5-length bodies (1.6 lengths; the stock one-length
    pre-check misses conflicts where the vehicles pass 1 to 1.5 lengths
    apart), (b) a vehicle already inside the box has the right of way over one
    that is not, and (c) a vehicle still on its approach lane is predicted at
    no less than ``gap_speed``: it asks "may I go now?" rather than "will I hit
    someone at my current, possibly zero, speed?" (highway-env's stopped
    vehicles see no conflict, start, and stop again inside the box). Use it
    with a higher ``regulation_frequency`` and ``conflict_horizon``.

    Predictions are computed once per vehicle per check (highway-env
    recomputes them for every pair; same values).
    """

    def __init__(self, *args, regulation: str = "highway-env", regulation_frequency: int = 2,
                 conflict_horizon: float = 3.0, gap_speed: float = 8.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if regulation not in REGULATIONS:
            raise ValueError(f"regulation: expected one of {REGULATIONS}, got {regulation!r}")
        self.regulation = regulation
        self.REGULATION_FREQUENCY = int(regulation_frequency)  # per instance: enforce_road_rules reads self.*
        self.conflict_horizon = float(conflict_horizon)
        self.gap_speed = float(gap_speed)
        self._predictions: dict = {}

    def enforce_road_rules(self) -> None:
        self._predictions = {}
        try:
            super().enforce_road_rules()
        finally:
            self._predictions = {}

    def _prediction(self, v, times: np.ndarray):
        key = id(v)
        if key not in self._predictions:
            if (self.regulation == "gap_acceptance" and isinstance(v, ControlledVehicle)
                    and v.lane_index[0].startswith("o")):
                # ControlledVehicle.predict_trajectory_constant_speed at max(speed, gap_speed)
                s0 = v.lane.local_coordinates(v.position)[0]
                route = v.route or [v.lane_index]
                speed = max(v.speed, self.gap_speed)
                pos_heads = [self.network.position_heading_along_route(route, s0 + speed * t, 0, v.lane_index)
                             for t in times]
                positions, headings = tuple(zip(*pos_heads))
            else:
                positions, headings = v.predict_trajectory_constant_speed(times)
            self._predictions[key] = (np.array(positions, dtype=float).reshape(-1, 2), list(headings))
        return self._predictions[key]

    def is_conflict_possible(self, v1, v2, horizon: Optional[float] = None, step: float = 0.25) -> bool:
        times = np.arange(step, self.conflict_horizon if horizon is None else horizon, step)
        p1, h1 = self._prediction(v1, times)
        p2, h2 = self._prediction(v2, times)
        reach = (1.6 if self.regulation == "gap_acceptance" else 1.0) * v1.LENGTH
        close = np.flatnonzero(np.linalg.norm(p2 - p1, axis=1) <= reach)
        for t in close:
            if he_utils.rotated_rectangles_intersect((p1[t], 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, h1[t]),
                                                     (p2[t], 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, h2[t])):
                return True
        return False

    def respect_priorities(self, v1, v2):
        if self.regulation == "gap_acceptance":
            in1, in2 = v1.lane_index[0].startswith("ir"), v2.lane_index[0].startswith("ir")
            if in1 != in2:
                return v2 if in1 else v1
        return RegulatedRoad.respect_priorities(v1, v2)


# --------------------------------------------------------------------------- env


class _StateObservation(ObservationType):
    """(1 + N, 5) float32 rows [present, x, y, heading, speed], ego first then agents in
    index order; a removed agent's row is all zeros. Heading wrapped to [-π, π)."""

    def space(self) -> spaces.Box:
        n = self.env.scene.num_agents + 1
        low = np.tile(np.array([0.0, -_POSITION_BOUND, -_POSITION_BOUND, -np.pi, -Vehicle.MAX_SPEED],
                               np.float32), (n, 1))
        high = np.tile(np.array([1.0, _POSITION_BOUND, _POSITION_BOUND, np.pi, Vehicle.MAX_SPEED],
                                np.float32), (n, 1))
        return spaces.Box(low=low, high=high, dtype=np.float32)

    def observe(self) -> np.ndarray:
        env = self.env
        out = np.zeros(self.space().shape, dtype=np.float32)
        if env.road is None or env.vehicle is None:
            return out
        states = env.vehicle_states()
        present = np.concatenate([[True], env.agent_present()])
        out[present, 0] = 1.0
        out[present, 1:] = states[present]
        return out



def _is_leaving(v: Vehicle) -> bool:
    """highway-env's IntersectionEnv._clear_vehicles rule."""
    return ("il" in v.lane_index[0] and "o" in v.lane_index[1]
            and v.lane.local_coordinates(v.position)[0] >= v.lane.length - _REMOVE_BEFORE_END)


class IntersectionEnv(SceneEnv):
    """The intersection scene (see the module docstring).

    Args:
        config: an :class:`IntersectionConfig`, a scene name ("fixed", "MC"),
            or a highway-env style dict whose ``"scene"`` entry is either of
            those or a dict of IntersectionConfig fields. Keys the scene
            determines (``_DERIVED_KEYS``) may not be set in the dict.
        render_mode: None, "rgb_array" (works headless) or "human".

    Observation: (1 + N, 5) float32 [present, x, y, heading, speed], ego first.
    Action: [acceleration, steering] in [-1, 1]², mapped linearly onto
    ``ego_acceleration_range`` and ``ego_steering_range`` (see
    :meth:`action_from_controls`).
    Reward: -1 on a crash, 1 once crossed, else 0 (a convenience).

    ``info`` per step:
        step (int), time [s] (= step / policy_frequency), ego (4,) [x, y,
        heading, speed], crashed, offroad, crossed (on the exit lane, at least
        ``exit_distance`` along it), in_intersection (the ego's centre inside
        the box, |x|, |y| < BOX_HALF_SIZE), agents (N, 4) (NaN rows for removed
        vehicles), agent_present (N,), agent_phi (N, 3) NaN (highway-env's
        controllers have no φ), agent_defensive (N,) False, agent_crashed (N,),
        agent_yielding (N,) (stopped by the priority rules right now),
        agent_exit (N,) int (corner number of each agent's exit, 0 south ..
        3 east).
    """

    scene_class = IntersectionConfig
    observation_class = _StateObservation
    centering = (0.5, 0.6)  # the ego drawn below the centre: the box ahead of it in view

    @classmethod
    def make_scene(cls, name: str) -> IntersectionConfig:
        return intersection_scene(name)

    def __init__(self, config: Any = None, render_mode: Optional[str] = None) -> None:
        self._agents: list[IntersectionIDMVehicle] = []
        self._agent_exit = np.zeros(0, dtype=int)
        self._route: tuple = ()
        self._ego_s0 = 0.0
        self.step_count = 0
        self._seeded = False
        super().__init__(config, render_mode)

    # ---------------------------------------------------------------- episode

    def _reset(self) -> None:
        cfg = self.scene
        rng = self.np_random
        n = cfg.num_agents
        ego_s, ego_v = float(cfg.ego_s), float(cfg.ego_speed)
        ss = np.array(cfg.agent_s, dtype=float)
        vs = np.array(cfg.agent_speed, dtype=float)
        turns = list(cfg.agent_turn)
        deltas = np.full(n, float(cfg.idm_delta))
        r = cfg.randomization
        if r is not None:
            # fixed draw order (ego s, ego speed, s, speeds, turns, exponents) so a seed fixes the episode
            if r.jitter_ego:
                ego_s += rng.uniform(-r.position_jitter, r.position_jitter)
                ego_v = float(np.clip(ego_v + rng.uniform(-r.speed_jitter, r.speed_jitter), *cfg.ego_speed_range))
            ss = ss + rng.uniform(-r.position_jitter, r.position_jitter, size=n)
            vs = np.maximum(vs + rng.uniform(-r.speed_jitter, r.speed_jitter, size=n), 0.0)
            names = list(TURNS)
            turns = [names[i] for i in rng.choice(3, size=n, p=np.array(r.turn_probabilities))]
            deltas = rng.uniform(*r.delta_range, size=n)

        with preserve_idm_class_attributes():
            # highway-env's intersection network (it reads only np_random and two config keys)
            _HighwayIntersectionEnv._make_road(self)
        net = self.road.network
        self.road = road = IntersectionRoad(
            network=net, np_random=self.np_random, record_history=cfg.show_trajectories,
            neighbour_vehicles_connected_lanes=bool(self.config["neighbour_vehicles_connected_lanes"]),
            regulation=cfg.regulation, regulation_frequency=cfg.regulation_frequency,
            conflict_horizon=cfg.conflict_horizon, gap_speed=cfg.gap_speed)
        road.torchprobe_lane_locator = LaneLocator(net)

        self._agents = []
        for approach, s, v, turn, delta in zip(cfg.agent_approach, ss, vs, turns, deltas):
            k = _corner(approach)
            agent = IntersectionIDMVehicle.make_on_lane(road, (f"o{k}", f"ir{k}", 0), longitudinal=float(s),
                                                        speed=float(v))
            agent.plan_route_to(f"o{exit_corner(approach, turn)}")
            agent.DELTA = float(delta)  # per instance, as highway-env's randomize_behavior
            self._agents.append(agent)
        self._agent_exit = np.array([exit_corner(a, t) for a, t in zip(cfg.agent_approach, turns)], dtype=int)

        self._route = route_lane_indices(EGO_APPROACH, cfg.ego_turn)
        lane = net.get_lane(self._route[0])
        ego = IntersectionEgo(road, lane.position(ego_s, 0.0), lane.heading_at(ego_s), ego_v)
        ego.MIN_SPEED, ego.MAX_SPEED = cfg.ego_speed_range  # per instance, before the first action
        ego.color = VehicleGraphics.EGO_COLOR
        self._ego_s0 = ego_s
        # ego last, as in highway-env's intersection
        road.vehicles = [*self._agents, ego]
        self.controlled_vehicles = [ego]
        self.step_count = 0

    def _simulate(self, action=None) -> None:
        super()._simulate(action)
        # highway-env's removal of vehicles at the end of their exit lane (the ego stays)
        ego = self.vehicle
        self.road.vehicles = [v for v in self.road.vehicles if v is ego or not _is_leaving(v)]
        self.step_count += 1

    # ---------------------------------------------------------------- bookkeeping

    @property
    def all_agents(self) -> tuple:
        """The N vehicles placed at reset, in index order, removed ones included."""
        return tuple(self._agents)

    @property
    def agents(self) -> list:
        """The agents still on the road, in index order (what ``observe`` reads).

        Nobody is spawned, so a ``HistoryBuffer(N, H)`` keeps agent i in slot i.
        """
        on_road = {id(v) for v in self.road.vehicles} if self.road is not None else set()
        return [a for a in self._agents if id(a) in on_road]

    def agent_present(self) -> np.ndarray:
        """(N,) bool: which agents are still on the road."""
        on_road = {id(v) for v in self.road.vehicles}
        return np.array([id(a) in on_road for a in self._agents], dtype=bool)

    def vehicle_states(self) -> np.ndarray:
        """(1 + N, 4) [x, y, heading, speed], ego first, float64; NaN rows for removed agents."""
        present = self.agent_present()
        rows = [vehicle_state(self.vehicle)]
        rows += [vehicle_state(a) if p else np.full(4, np.nan) for a, p in zip(self._agents, present)]
        return np.stack(rows)

    @property
    def route(self) -> tuple[tuple[str, str, int], ...]:
        """The ego's lanes: approach, inside the box, exit."""
        return self._route

    @property
    def route_speed(self) -> float:
        """Desired speed along the route [m/s]."""
        return float(self.scene.route_speed)

    def route_polyline(self, spacing: float = 1.0) -> np.ndarray:
        """(P, 2) points along the ego's route, ``spacing`` apart along the lanes, from the
        ego's initial position to the end of its exit lane (the last point exactly there)."""
        if not spacing > 0:
            raise ValueError(f"route_polyline: spacing must be > 0, got {spacing!r}")
        lanes = [self.road.network.get_lane(i) for i in self._route]
        starts = [self._ego_s0, 0.0, 0.0]
        lengths = [lane.length - s0 for lane, s0 in zip(lanes, starts)]
        total = float(sum(lengths))
        s = np.append(np.arange(0.0, total, spacing), total)
        if len(s) > 1 and s[-1] - s[-2] < 1e-9:
            s = s[:-1]
        bounds = np.cumsum([0.0] + lengths)
        points = np.empty((len(s), 2))
        for j, sj in enumerate(s):
            i = min(int(np.searchsorted(bounds, sj, side="right")) - 1, 2)
            points[j] = lanes[i].position(starts[i] + sj - bounds[i], 0.0)
        return points

    def ego_crossed(self) -> bool:
        """On the exit lane (within half a lane width of its centre line) at least exit_distance along it."""
        v = self.vehicle
        lane = self.road.network.get_lane(self._route[2])
        s, lat = lane.local_coordinates(v.position)
        return bool(self.scene.exit_distance <= s <= lane.length and abs(lat) <= 0.5 * lane.width_at(s))

    def ego_in_intersection(self) -> bool:
        """The ego's centre inside the square box where the lanes cross."""
        x, y = self.vehicle.position
        return bool(abs(x) < BOX_HALF_SIZE and abs(y) < BOX_HALF_SIZE)

    def _info(self, obs, action=None) -> dict:
        states = self.vehicle_states()
        present = self.agent_present()
        n = self.scene.num_agents
        return {
            "step": self.step_count,
            "time": self.step_count / self.scene.policy_frequency,
            "ego": states[0],
            "crashed": bool(self.vehicle.crashed),
            "offroad": not bool(self.vehicle.on_road),
            "crossed": self.ego_crossed(),
            "in_intersection": self.ego_in_intersection(),
            "agents": states[1:],
            "agent_present": present,
            "agent_phi": np.full((n, 3), np.nan),
            "agent_defensive": np.zeros(n, dtype=bool),
            "agent_crashed": np.array([bool(a.crashed) and p for a, p in zip(self._agents, present)], dtype=bool),
            "agent_yielding": np.array([bool(getattr(a, "is_yielding", False)) and p
                                        for a, p in zip(self._agents, present)], dtype=bool),
            "agent_exit": self._agent_exit.copy(),
        }

    def _reward(self, action) -> float:
        if self.vehicle.crashed:
            return -1.0
        return float(self.ego_crossed())

    def _is_terminated(self) -> bool:
        v = self.vehicle
        return bool(v.crashed or self.ego_crossed() or (self.scene.offroad_terminal and not v.on_road))

    def _is_truncated(self) -> bool:
        return self.step_count >= self.scene.duration_steps

    # ---------------------------------------------------------------- helpers

__all__ = [
    "APPROACHES", "TURNS", "BOX_HALF_SIZE", "IntersectionConfig", "IntersectionRandomization",
    "INTERSECTION_FIXED", "INTERSECTION_MC", "SCENES", "scene_name", "intersection_scene",
    "IntersectionEnv", "IntersectionIDMVehicle", "IntersectionEgo", "exit_corner", "route_lane_indices",
    "preserve_idm_class_attributes",
]
