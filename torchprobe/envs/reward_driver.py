"""The agents' true controller in the lane-change scenes: a reactive reward maximiser.

Each agent keeps its lane and, at every control step (10 Hz), takes the candidate
acceleration that maximises its reward over a short horizon, the model of
:mod:`torchprobe.driver_model` (the reward, its features and the safety rule are
described there; the ego's belief scores the drivers' choices with the same model).
Lateral control is highway-env's ``steering_control`` on its own lane,
recomputed every simulation sub-step.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from ..config import DriverConfig
from ..driver_model import PHI_AGGRESSIVE, choose_acceleration

#: Display colours (RGB): defensive agents blue, aggressive ones orange.
COLOR_DEFENSIVE = (100, 200, 255)
COLOR_AGGRESSIVE = (255, 160, 60)


def lane_frame(lane, vehicle: Vehicle) -> np.ndarray:
    """[s, l, v_s, v_l] of a vehicle in a lane's frame (velocity along the heading)."""
    s, l = lane.local_coordinates(vehicle.position)
    rel = vehicle.heading - lane.heading_at(s)
    return np.array([s, l, vehicle.speed * np.cos(rel), vehicle.speed * np.sin(rel)])


def decide_together(drivers: Sequence["RewardDriver"]) -> np.ndarray:
    """Accelerations of several drivers on one road from one snapshot, in one batched call.

    Drivers must share a DriverConfig (they do within a scene); each sees every
    other vehicle on the road (the ego included) in its own lane frame.
    Returns (len(drivers),) [m/s²].
    """
    if not drivers:
        return np.zeros(0)
    cfg = drivers[0].config
    if any(d.config != cfg for d in drivers[1:]):
        return np.concatenate([decide_together([d]) for d in drivers])
    vehicles = drivers[0].road.vehicles
    J = max(len(vehicles) - 1, 1)
    state = np.zeros((len(drivers), 3))
    others = np.zeros((len(drivers), J, 4))
    mask = np.zeros((len(drivers), J), dtype=bool)
    for n, d in enumerate(drivers):
        lane = d.road.network.get_lane(d.target_lane_index)
        state[n] = lane_frame(lane, d)[:3]
        rows = [lane_frame(lane, v) for v in vehicles if v is not d]
        if rows:
            others[n, :len(rows)] = rows
            mask[n, :len(rows)] = True
    phi = np.stack([d.phi for d in drivers])
    v_bar = np.array([d.v_bar for d in drivers])
    return choose_acceleration(state, others, mask, phi, v_bar, cfg)


class RewardDriver(ControlledVehicle):
    """An agent that keeps its lane and picks its acceleration by maximising φᵀ features.

    It decides its acceleration once every ``decision_period`` calls of ``act()``
    (highway-env calls ``act()`` once per simulation sub-step, so a period of
    simulation_frequency / policy_frequency decides at the control rate, 10 Hz)
    and holds it in between; its steering is recomputed every sub-step.

    Why at the control rate: the decisions then fall at the same instants for a
    10 or 20 Hz simulation, they match the 0.1 s steps at which the ego's
    planner models and observes the agents, and they cost half as much at 20 Hz.

    All settings are per instance (nothing is set at class level), and nothing
    here reads IDMVehicle's class attributes, which other highway-env scenes
    change process-wide.
    """

    def __init__(self, road: Road, position, heading: float = 0.0, speed: float = 0.0,
                 target_lane_index: Optional[LaneIndex] = None, *, phi: Sequence[float] = PHI_AGGRESSIVE,
                 v_bar: float = 6.0, config: Optional[DriverConfig] = None, decision_period: int = 1):
        super().__init__(road, position, heading, speed, target_lane_index=target_lane_index, target_speed=v_bar)
        self.config = config or DriverConfig()
        self.v_bar = float(v_bar)
        self.decision_period = int(decision_period)
        if self.decision_period < 1:
            raise ValueError("decision_period must be >= 1")
        self.phi = phi
        self.acceleration_command = 0.0  # [m/s²] the held decision
        self._ticks = 0  # act() calls so far
        self._decided_at = -1  # value of _ticks at the last decision

    @property
    def phi(self) -> np.ndarray:
        """(3,) weights [speed, distance, lane keeping]; setting it also recolours the car."""
        return self._phi

    @phi.setter
    def phi(self, value: Sequence[float]) -> None:
        value = np.asarray(value, dtype=float).reshape(3).copy()
        if not np.all(np.isfinite(value)):
            raise ValueError(f"phi must be finite, got {value}")
        self._phi = value
        self.color = COLOR_DEFENSIVE if value[1] > value[0] else COLOR_AGGRESSIVE

    @classmethod
    def create_from(cls, vehicle: "RewardDriver") -> "RewardDriver":
        v = cls(vehicle.road, vehicle.position, vehicle.heading, vehicle.speed,
                target_lane_index=getattr(vehicle, "target_lane_index", None),
                phi=getattr(vehicle, "phi", PHI_AGGRESSIVE), v_bar=getattr(vehicle, "v_bar", vehicle.speed),
                config=getattr(vehicle, "config", None), decision_period=getattr(vehicle, "decision_period", 1))
        return v

    def decide(self) -> float:
        """Choose this agent's acceleration from the current positions of every vehicle."""
        return float(decide_together([self])[0])

    def act(self, action=None) -> None:
        """Decide at the start of each decision period, steer every sub-step."""
        if self.crashed:
            # highway-env's clip_actions brakes a crashed car to a stop
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        if self._ticks % self.decision_period == 0 and self._decided_at != self._ticks:
            # one batched evaluation for every driver on the road due now: they all
            # see the same snapshot (road.act() runs before any vehicle moves)
            due = [v for v in self.road.vehicles if isinstance(v, RewardDriver) and not v.crashed
                   and v._ticks % v.decision_period == 0 and v._decided_at != v._ticks]
            for v, a in zip(due, decide_together(due)):
                v.acceleration_command = float(a)
                v._decided_at = v._ticks
        self._ticks += 1
        steering = float(np.clip(self.steering_control(self.target_lane_index),
                                 -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        Vehicle.act(self, {"steering": steering, "acceleration": self.acceleration_command})

    def step(self, dt: float) -> None:
        # brake to exactly 0 instead of reversing (Vehicle.step integrates v += a dt unclipped)
        if not self.crashed and self.speed + self.action["acceleration"] * dt < 0.0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)
