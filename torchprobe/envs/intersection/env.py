"""The intersection as a gymnasium env (highway-env scene): reset places the vehicles, step runs
the simulator, observations are plain state rows."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
from gymnasium import spaces

from highway_env.envs.common.observation import ObservationType
from highway_env.envs.intersection_env import IntersectionEnv as _HighwayIntersectionEnv
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from ..observe import vehicle_state
from ..scene_env import SceneEnv
from .config import (INTERSECTION_FIXED, INTERSECTION_MC, IntersectionConfig, IntersectionRandomization, SCENES,
                     intersection_scene, scene_name)
from .road import (APPROACHES, BOX_HALF_SIZE, EGO_APPROACH, TURNS, _POSITION_BOUND, _REMOVE_BEFORE_END, _corner,
                   exit_corner, route_lane_indices)
from .rules import IntersectionRoad
from .vehicles import IntersectionEgo, IntersectionIDMVehicle, LaneLocator, preserve_idm_class_attributes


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

    def goal_reached(self, info: dict) -> bool:
        return bool(info["crossed"])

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

    def route_stop(self) -> float:
        """The approach lane's end (the box's edge) less half the ego's length, along
        :meth:`route_polyline` (which starts at the ego's initial position)."""
        lane = self.road.network.get_lane(self._route[0])
        return float(lane.length - self._ego_s0 - 0.5 * self.vehicle.LENGTH)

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
