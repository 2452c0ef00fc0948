"""The intersection's vehicles: IDM agents on planned routes, the ego, a fast lane locator, and the
guard of IDMVehicle's process-wide tuning."""
from __future__ import annotations

import contextlib
import math
from typing import Iterator

import numpy as np

from highway_env.vehicle.behavior import IDMVehicle

from ..lane_change import EgoVehicle
from .road import _IDM_PROCESS_ATTRS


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

    def step(self, dt: float) -> None:
        # a braking driver stops: highway-env's IDM brakes through zero into reverse (its
        # speed is clipped only at -40 m/s), into whoever waits behind it (docs/evaluation.md)
        if not self.crashed and self.speed >= 0:
            self.action["acceleration"] = max(float(self.action["acceleration"]), -self.speed / dt)
        super().step(dt)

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
