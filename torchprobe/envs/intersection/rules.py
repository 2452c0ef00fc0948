"""Right of way at the intersection: highway-env's RegulatedRoad with per-instance settings and
the gap-acceptance fixes."""
from __future__ import annotations

from typing import Optional

import numpy as np

from highway_env import utils as he_utils
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.controller import ControlledVehicle
from .road import REGULATIONS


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
