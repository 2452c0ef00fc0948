"""Lane change with reactive agents (paper Sec. V-A, V-B) as a highway-env scene.

A straight three-lane road, lanes 4 m wide with centre lines at y = 0, 4, 8
(highway-env's y points down the screen, so lane 0 at y = 0 is the top lane;
traffic drives towards +x). The ego starts in the top lane and must merge into
the middle (target) lane, where N agents drive, each a :class:`RewardDriver`
with its own φ (defensive agents yield to a car that noses in, aggressive ones
hold their speed).

Geometry of the presets (x of the vehicle centres at t = 0, all at 6 m/s = v̄)::

    y = 0  top lane     ·············· ego x=57 ··························
    y = 4  target lane  agent 0 x=50 ······ agent 1 x=64 ······ agent 2 x=78
    y = 8  bottom lane  (empty)

(the road starts at x = 0, so there is room to drop back behind agent 0)

Agents are indexed trailing first (agent 0 is "vehicle 1" in the paper). They
are 14 m apart centre to centre: 9 m bumper to bumper, so a 5 m ego fits
between two of them with 2 m at each end, exactly the agents' minimum gap
(``DriverConfig.min_gap``): the merge is only comfortable if a defensive agent
drops back. The ego starts alongside the gap between agents 0 and 1, 7 m ahead
of agent 0 and 7 m behind agent 1, so it can merge ahead of agent 0 (A.1, B.x),
move up and merge ahead of agent 1 (A.2), or drop back behind agent 0 (A.3).

Scenes (:data:`SCENES`): A.1 trailing agent defensive, A.2 middle agent
defensive, A.3 all aggressive (N = 3); B.1 / B.2 N = 2, agent 0 switches
defensive -> aggressive at step 20 / 70 (2 s / 7 s at 10 Hz); ``MC``: spawns
jittered and φ drawn per agent from the reset seed.

Time is counted in integer control steps (10 Hz); each env step runs
``simulation_frequency / policy_frequency`` simulator sub-steps. The episode
terminates on an ego crash and is truncated after ``duration`` seconds
(``duration_steps`` steps).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

import numpy as np
from gymnasium import spaces

from highway_env.envs.common.observation import ObservationType
from highway_env.road.lane import AbstractLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from ..config import ConfigError, DriverConfig
from ..driver_model import PHI_AGGRESSIVE, PHI_AGGRESSIVE_MC, PHI_DEFENSIVE
from .observe import vehicle_state
from .reward_driver import RewardDriver
from .scene_config import SceneConfigMixin, check_finite_fields
from .scene_env import SceneEnv

#: Lane width of highway-env's straight road [m].
LANE_WIDTH = float(AbstractLane.DEFAULT_WIDTH)
#: Number of lanes of the road.
NUM_LANES = 3
#: Nodes of the single road segment.
ROAD_NODES = ("0", "1")
#: Bound of the observation box on x and y [m] (finite, so the checker does not warn).
_POSITION_BOUND = 1e6


def _phi3(name: str, value) -> tuple[float, float, float]:
    try:
        t = tuple(float(v) for v in value)
    except TypeError:
        raise ConfigError(f"{name}: expected 3 numbers, got {value!r}") from None
    if len(t) != 3 or not all(np.isfinite(t)):
        raise ConfigError(f"{name}: expected 3 finite numbers, got {value!r}")
    return t


@dataclass(frozen=True)
class BehaviourSwitch:
    """One agent's φ changes at a given control step (the time-varying scenes B.x)."""

    agent: int  # index of the agent (0 = trailing)
    step: int  # control step from which the new φ is used: t = step / policy_frequency [s]
    phi: tuple[float, float, float]  # the new φ [speed, distance, lane keeping]

    def __post_init__(self):
        object.__setattr__(self, "phi", _phi3("switch.phi", self.phi))
        if not isinstance(self.step, (int, np.integer)) or isinstance(self.step, bool) or self.step < 0:
            raise ConfigError(f"switch.step: expected a non-negative integer step count, got {self.step!r}")
        if not isinstance(self.agent, (int, np.integer)) or self.agent < 0:
            raise ConfigError(f"switch.agent: expected a non-negative agent index, got {self.agent!r}")


@dataclass(frozen=True)
class Randomization:
    """Monte Carlo spawns and behaviours, drawn at every reset from the env's seeded RNG."""

    position_jitter: float = 3.0  # [m] half-width of a uniform offset added to every initial x (agents and ego)
    speed_jitter: float = 1.0  # [m/s] half-width of a uniform offset added to every initial speed
    p_defensive: float = 0.5  # [-] probability that an agent is defensive (else aggressive), per agent
    phi_aggressive: tuple[float, float, float] = PHI_AGGRESSIVE_MC  # mean φ of an aggressive agent (paper Sec. V-C)
    phi_defensive: tuple[float, float, float] = PHI_DEFENSIVE  # mean φ of a defensive agent
    phi_std: float = 0.05  # [-] std of the Gaussian around the mean, per component
    phi_min: float = 0.0  # [-] draws are clipped below at this (a negative weight would invert a feature)

    def __post_init__(self):
        check_finite_fields(self, "randomization.")
        object.__setattr__(self, "phi_aggressive", _phi3("randomization.phi_aggressive", self.phi_aggressive))
        object.__setattr__(self, "phi_defensive", _phi3("randomization.phi_defensive", self.phi_defensive))
        for name in ("position_jitter", "speed_jitter", "phi_std"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"randomization.{name}: must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.p_defensive <= 1.0:
            raise ConfigError(f"randomization.p_defensive: must be in [0, 1], got {self.p_defensive!r}")


@dataclass(frozen=True)
class LaneChangeConfig(SceneConfigMixin):
    """One lane-change scene. Agents are listed trailing first; x is along the road.

    ``from_dict`` / ``replace`` take nested mappings for ``switch``,
    ``randomization`` and ``driver`` (:class:`SceneConfigMixin`).
    """

    _nested: ClassVar[dict[str, type]] = {"switch": BehaviourSwitch, "randomization": Randomization,
                                          "driver": DriverConfig}

    num_agents: int = 3  # N, agents in the target lane
    agent_x: tuple[float, ...] = (50.0, 64.0, 78.0)  # [m] initial centre x of each agent
    agent_speed: tuple[float, ...] = (6.0, 6.0, 6.0)  # [m/s] initial speed of each agent
    agent_phi: tuple[tuple[float, float, float], ...] = (PHI_DEFENSIVE, PHI_AGGRESSIVE, PHI_AGGRESSIVE)  # φ per agent
    v_bar: float = 6.0  # [m/s] the agents' desired speed v̄
    ego_x: float = 57.0  # [m] initial centre x of the ego
    ego_speed: float = 6.0  # [m/s] initial speed of the ego
    ego_lane: int = 0  # lane the ego starts in (0 = top, y = 0)
    target_lane: int = 1  # lane the ego must merge into, where the agents drive (y = 4)
    duration: float = 15.0  # [s] episode length; must be a whole number of control steps
    simulation_frequency: int = 20  # [Hz] simulator sub-steps per second; a multiple of policy_frequency
    policy_frequency: int = 10  # [Hz] control steps per second (the ego's and the agents' decisions)
    seed: Optional[int] = None  # seed of the first reset() that gets none (later ones continue its stream)
    switch: Optional[BehaviourSwitch] = None  # behaviour switch of one agent (scenes B.x)
    randomization: Optional[Randomization] = None  # Monte Carlo draws at every reset (scene MC)
    driver: DriverConfig = field(default_factory=DriverConfig)  # how the agents evaluate their candidates
    road_length: float = 1000.0  # [m] length of the straight road
    ego_acceleration_range: tuple[float, float] = (-5.0, 5.0)  # [m/s²] action[0] = -1 .. 1 maps onto this
    ego_steering_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)  # [rad] action[1] = -1 .. 1 maps onto this
    ego_speed_range: tuple[float, float] = (0.0, 40.0)  # [m/s] the ego's speed is held here (0: never reverses)
    offroad_terminal: bool = False  # also terminate when the ego leaves the road
    screen_width: int = 800  # [px] rendering
    screen_height: int = 200  # [px] rendering
    scaling: float = 8.0  # [px/m] rendering
    show_trajectories: bool = False  # draw the vehicles' recent trails when rendering

    def __post_init__(self):
        check_finite_fields(self, "")
        n = self.num_agents
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ConfigError(f"num_agents: expected a non-negative integer, got {n!r}")
        for name in ("agent_x", "agent_speed"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != n:
                raise ConfigError(f"{name}: expected {n} entries (num_agents), got {len(value)}")
            object.__setattr__(self, name, value)
        phis = tuple(_phi3(f"agent_phi[{i}]", p) for i, p in enumerate(self.agent_phi))
        if len(phis) != n:
            raise ConfigError(f"agent_phi: expected {n} entries (num_agents), got {len(phis)}")
        object.__setattr__(self, "agent_phi", phis)
        if any(np.diff(self.agent_x) <= 0):
            raise ConfigError(f"agent_x: agents must be listed trailing first (increasing x), got {self.agent_x}")
        for name in ("ego_lane", "target_lane"):
            if getattr(self, name) not in range(NUM_LANES):
                raise ConfigError(f"{name}: expected a lane in 0..{NUM_LANES - 1}, got {getattr(self, name)!r}")
        if abs(self.ego_lane - self.target_lane) != 1:
            raise ConfigError(f"target_lane: must be next to ego_lane {self.ego_lane}, got {self.target_lane}")
        self._check_timing()
        self._check_nested(required=("driver",))
        if self.switch is not None and self.switch.agent >= n:
            raise ConfigError(f"switch.agent: {self.switch.agent} but there are {n} agents")
        if self.v_bar < 0 or self.ego_speed < 0 or any(v < 0 for v in self.agent_speed):
            raise ConfigError("v_bar, ego_speed, agent_speed: speeds must be >= 0")
        lo, hi = self.ego_speed_range
        if not lo <= self.ego_speed <= hi:
            raise ConfigError(f"ego_speed: {self.ego_speed} m/s outside ego_speed_range {self.ego_speed_range}")
        if self.road_length <= max((self.ego_x,) + self.agent_x, default=0.0):
            raise ConfigError(f"road_length: {self.road_length} m does not reach past the spawns")


# --------------------------------------------------------------------------- presets

_THREE = dict(num_agents=3, agent_x=(50.0, 64.0, 78.0), agent_speed=(6.0, 6.0, 6.0))
_TWO = dict(num_agents=2, agent_x=(50.0, 64.0), agent_speed=(6.0, 6.0))
# The A scenes: the ego starts beside the front gap (between the middle and the
# leading vehicle), as B's ego does beside its only gap, so that it probes the
# middle driver first, then drops back to the trailing one, then behind it: the
# paper's three outcomes in turn (A.2, A.1, A.3). Beside the gap in front of the
# trailing vehicle (x 57) A.2 played out as A.3: the middle
# driver reacts only to what is ahead of it, and the ego never got there.
# 25 s: A.3's ego falls back past both drivers (about 30 m) and merges at 18 s.
_A = dict(_THREE, ego_x=71.0, duration=25.0)

#: A.1: the trailing agent (0) is defensive, the others aggressive.
LANE_CHANGE_A1 = LaneChangeConfig(**_A, agent_phi=(PHI_DEFENSIVE, PHI_AGGRESSIVE, PHI_AGGRESSIVE))
#: A.2: the middle agent (1) is defensive.
LANE_CHANGE_A2 = LaneChangeConfig(**_A, agent_phi=(PHI_AGGRESSIVE, PHI_DEFENSIVE, PHI_AGGRESSIVE))
#: A.3: all aggressive.
LANE_CHANGE_A3 = LaneChangeConfig(**_A, agent_phi=(PHI_AGGRESSIVE,) * 3)
#: B.1: N = 2, agent 0 (trailing) defensive, aggressive from step 20 (t = 2 s).
LANE_CHANGE_B1 = LaneChangeConfig(**_TWO, agent_phi=(PHI_DEFENSIVE, PHI_AGGRESSIVE),
                                  switch=BehaviourSwitch(agent=0, step=20, phi=PHI_AGGRESSIVE))
#: B.2: as B.1 with the switch at step 70 (t = 7 s).
LANE_CHANGE_B2 = LaneChangeConfig(**_TWO, agent_phi=(PHI_DEFENSIVE, PHI_AGGRESSIVE),
                                  switch=BehaviourSwitch(agent=0, step=70, phi=PHI_AGGRESSIVE))
#: Monte Carlo: the A geometry jittered (the ego beside the front gap, 25 s), each
#: agent defensive with probability 0.5 and its φ drawn around the paper's means;
#: ``agent_phi`` is ignored (redrawn).
LANE_CHANGE_MC = LaneChangeConfig(**_A, agent_phi=(PHI_AGGRESSIVE,) * 3, randomization=Randomization())

#: Preset scenes by canonical name.
SCENES: dict[str, LaneChangeConfig] = {
    "A.1": LANE_CHANGE_A1, "A.2": LANE_CHANGE_A2, "A.3": LANE_CHANGE_A3,
    "B.1": LANE_CHANGE_B1, "B.2": LANE_CHANGE_B2, "MC": LANE_CHANGE_MC,
}


def scene_name(name: str) -> str:
    """Canonical scene name: 'a1', 'A.1', 'lane_change_a1' -> 'A.1'; 'mc', 'lane_change_mc' -> 'MC'."""
    key = str(name).strip().upper().replace("-", "_")
    if key.startswith("LANE_CHANGE_"):
        key = key[len("LANE_CHANGE_"):]
    key = key.replace(".", "").replace("_", "")
    if len(key) == 2 and key[0] in "AB" and key[1].isdigit():
        key = f"{key[0]}.{key[1]}"
    if key not in SCENES:
        raise KeyError(f"unknown lane-change scene {name!r}; known: {sorted(SCENES)}")
    return key


def lane_change_scene(name: str, **overrides) -> LaneChangeConfig:
    """Preset config by name (see :func:`scene_name`), with fields overridden."""
    cfg = SCENES[scene_name(name)]
    return cfg.replace(**overrides) if overrides else cfg


def lane_change_mc(**overrides) -> LaneChangeConfig:
    """The Monte Carlo preset (randomised at every reset), with fields overridden."""
    return lane_change_scene("MC", **overrides)


# --------------------------------------------------------------------------- env


class EgoVehicle(Vehicle):
    """highway-env's kinematic ego whose speed stays in [MIN_SPEED, MAX_SPEED] exactly.

    ``ContinuousAction(speed_range=...)`` only pulls the speed back once it is out
    of range (by a 1/s proportional term), so full braking overshoots to a
    negative speed for a while; this clamps the acceleration within the sub-step.
    Same dynamics otherwise.
    """

    def step(self, dt: float) -> None:
        if not self.crashed:
            a = float(self.action["acceleration"])
            self.action["acceleration"] = float(np.clip(a, (self.MIN_SPEED - self.speed) / dt,
                                                        (self.MAX_SPEED - self.speed) / dt))
        super().step(dt)


class _StateObservation(ObservationType):
    """(1 + N, 4) float32 rows [x, y, heading, speed], ego first then agents in index order.

    Read straight from the vehicles (highway-env's pandas Kinematics observation
    costs more than the whole simulation step). Heading wrapped to [-π, π).
    """

    def space(self) -> spaces.Box:
        n = self.env.scene.num_agents + 1
        low = np.tile(np.array([-_POSITION_BOUND, -_POSITION_BOUND, -np.pi, -Vehicle.MAX_SPEED], np.float32), (n, 1))
        high = np.tile(np.array([_POSITION_BOUND, _POSITION_BOUND, np.pi, Vehicle.MAX_SPEED], np.float32), (n, 1))
        return spaces.Box(low=low, high=high, dtype=np.float32)

    def observe(self) -> np.ndarray:
        env = self.env
        if env.road is None:
            return np.zeros(self.space().shape, dtype=np.float32)
        return env.vehicle_states().astype(np.float32)



class LaneChangeEnv(SceneEnv):
    """The lane-change scene (see the module docstring).

    Args:
        config: a :class:`LaneChangeConfig`, a scene name, or a highway-env style
            dict whose ``"scene"`` entry is either of those or a dict of
            LaneChangeConfig fields. Keys the scene determines (frequencies,
            action, duration, screen size, ...: ``_DERIVED_KEYS``) may not be
            set in the dict.
        render_mode: None, "rgb_array" (works headless) or "human".

    Observation: (1 + N, 4) float32 [x, y, heading, speed], ego first.
    Action: [acceleration, steering] in [-1, 1]², mapped linearly onto
    ``ego_acceleration_range`` and ``ego_steering_range`` (see
    :meth:`action_from_controls`).
    Reward: 1 while the ego's body is inside the target lane, -1 on a crash,
    else 0 (a convenience; the runner scores episodes from ``info``).

    ``info`` per step:
        step (int, control steps so far), time [s] (= step / policy_frequency),
        ego (4,) [x, y, heading, speed], crashed, offroad,
        in_target_lane (the ego's whole body, all four corners, inside the
        target lane), ego_lateral (the ego centre's offset from the target
        lane's centre line [m]), agents (N, 4), agent_phi (N, 3) (φ in force
        from now on), agent_defensive (N,) (drawn class in MC, else φ2 > φ1),
        agent_accel (N,) [m/s²] (the decisions of the last step),
        agent_crashed (N,).
    """

    scene_class = LaneChangeConfig
    observation_class = _StateObservation

    @classmethod
    def goal_reached(self, info: dict) -> bool:
        return bool(info["in_target_lane"])

    def type_threshold(self) -> float:
        """The midpoint of the defensive and aggressive drivers' mean φ₂ (0.425)."""
        r = self.scene.randomization
        d, a = (r.phi_defensive, r.phi_aggressive) if r is not None else (PHI_DEFENSIVE, PHI_AGGRESSIVE)
        return 0.5 * (float(d[1]) + float(a[1]))

    def make_scene(cls, name: str) -> LaneChangeConfig:
        return lane_change_scene(name)

    def __init__(self, config: Any = None, render_mode: Optional[str] = None) -> None:
        self.agents: list[RewardDriver] = []
        self.step_count = 0
        self._defensive = np.zeros(0, dtype=bool)
        self._seeded = False
        super().__init__(config, render_mode)

    # ---------------------------------------------------------------- episode

    def _reset(self) -> None:
        cfg = self.scene
        rng = self.np_random
        ego_x, ego_v = cfg.ego_x, cfg.ego_speed
        xs = np.array(cfg.agent_x, dtype=float)
        vs = np.array(cfg.agent_speed, dtype=float)
        phis = np.array(cfg.agent_phi, dtype=float).reshape(cfg.num_agents, 3)
        defensive = phis[:, 1] > phis[:, 0]
        r = cfg.randomization
        if r is not None:
            # fixed draw order (ego, positions, speeds, classes, φ) so a seed fixes the episode
            n = cfg.num_agents
            ego_x += rng.uniform(-r.position_jitter, r.position_jitter)
            ego_v = float(np.clip(ego_v + rng.uniform(-r.speed_jitter, r.speed_jitter), *cfg.ego_speed_range))
            xs = xs + rng.uniform(-r.position_jitter, r.position_jitter, size=n)
            vs = np.maximum(vs + rng.uniform(-r.speed_jitter, r.speed_jitter, size=n), 0.0)
            defensive = rng.uniform(size=n) < r.p_defensive
            means = np.where(defensive[:, None], np.array(r.phi_defensive), np.array(r.phi_aggressive))
            phis = np.maximum(means + r.phi_std * rng.standard_normal((n, 3)), r.phi_min)
        self._defensive = defensive

        net = RoadNetwork.straight_road_network(NUM_LANES, length=cfg.road_length, nodes_str=ROAD_NODES,
                                                speed_limit=cfg.ego_speed_range[1])
        self.road = Road(network=net, np_random=rng, record_history=cfg.show_trajectories)
        ego_lane = net.get_lane((*ROAD_NODES, cfg.ego_lane))
        ego = EgoVehicle(self.road, ego_lane.position(ego_x, 0.0), ego_lane.heading_at(ego_x), ego_v)
        # per instance, before the first action sets them (ContinuousAction writes them on the vehicle)
        ego.MIN_SPEED, ego.MAX_SPEED = cfg.ego_speed_range
        ego.color = VehicleGraphics.EGO_COLOR
        target = (*ROAD_NODES, cfg.target_lane)
        lane = net.get_lane(target)
        self.agents = [
            RewardDriver(self.road, lane.position(x, 0.0), lane.heading_at(x), v, target_lane_index=target,
                         phi=phi, v_bar=cfg.v_bar, config=cfg.driver, decision_period=cfg.substeps)
            for x, v, phi in zip(xs, vs, phis)
        ]
        self.road.vehicles = [ego, *self.agents]
        self.controlled_vehicles = [ego]
        self.step_count = 0
        self._apply_switch()

    def _apply_switch(self) -> None:
        sw = self.scene.switch
        if sw is not None and self.step_count == sw.step:
            self.agents[sw.agent].phi = sw.phi
            self._defensive[sw.agent] = sw.phi[1] > sw.phi[0]  # the class in force, as info reports it

    def _simulate(self, action=None) -> None:
        super()._simulate(action)
        self.step_count += 1
        self._apply_switch()  # from this step on, decisions use the new φ

    # ---------------------------------------------------------------- bookkeeping

    @property
    def target_lane_index(self) -> tuple[str, str, int]:
        return (*ROAD_NODES, self.scene.target_lane)

    def vehicle_states(self) -> np.ndarray:
        """(1 + N, 4) [x, y, heading, speed], ego first, float64."""
        return np.stack([vehicle_state(v) for v in [self.vehicle, *self.agents]])

    def ego_in_target_lane(self) -> bool:
        """Whether all four corners of the ego's body lie inside the target lane."""
        v = self.vehicle
        lane = self.road.network.get_lane(self.target_lane_index)
        s, lat = lane.local_coordinates(v.position)
        rel = v.heading - lane.heading_at(s)
        reach = abs(lat) + 0.5 * v.LENGTH * abs(np.sin(rel)) + 0.5 * v.WIDTH * abs(np.cos(rel))
        return bool(reach <= 0.5 * lane.width_at(s))

    def _info(self, obs, action=None) -> dict:
        states = self.vehicle_states()
        lane = self.road.network.get_lane(self.target_lane_index)
        return {
            "step": self.step_count,
            "time": self.step_count / self.scene.policy_frequency,
            "ego": states[0],
            "crashed": bool(self.vehicle.crashed),
            "offroad": not bool(self.vehicle.on_road),
            "in_target_lane": self.ego_in_target_lane(),
            "ego_lateral": float(lane.local_coordinates(self.vehicle.position)[1]),
            "agents": states[1:],
            "agent_phi": np.array([a.phi for a in self.agents], dtype=float).reshape(-1, 3),
            "agent_defensive": self._defensive.copy(),
            "agent_accel": np.array([a.acceleration_command for a in self.agents], dtype=float),
            "agent_crashed": np.array([a.crashed for a in self.agents], dtype=bool),
        }

    def _reward(self, action) -> float:
        if self.vehicle.crashed:
            return -1.0
        return float(self.ego_in_target_lane())

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or (self.scene.offroad_terminal and not self.vehicle.on_road))

    def _is_truncated(self) -> bool:
        return self.step_count >= self.scene.duration_steps

    # ---------------------------------------------------------------- helpers
