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

Modules, one job each: :mod:`.road` (geometry and routes), :mod:`.config` (the
scene config and presets), :mod:`.vehicles` (agents, ego, lane locator),
:mod:`.rules` (right of way), :mod:`.env` (the gymnasium env).
"""
from .config import (INTERSECTION_FIXED, INTERSECTION_MC, SCENES, IntersectionConfig, IntersectionRandomization,
                     intersection_scene, scene_name)
from .env import IntersectionEnv
from .road import (APPROACH_LENGTH, APPROACHES, BOX_HALF_SIZE, EGO_APPROACH, LANE_WIDTH, REGULATIONS, TURNS,
                   exit_corner, route_lane_indices)
from .rules import IntersectionRoad
from .vehicles import IntersectionEgo, IntersectionIDMVehicle, LaneLocator, preserve_idm_class_attributes

__all__ = [
    "APPROACHES", "APPROACH_LENGTH", "BOX_HALF_SIZE", "EGO_APPROACH", "INTERSECTION_FIXED", "INTERSECTION_MC",
    "IntersectionConfig", "IntersectionEgo", "IntersectionEnv", "IntersectionIDMVehicle", "IntersectionRandomization",
    "IntersectionRoad", "LANE_WIDTH", "LaneLocator", "REGULATIONS", "SCENES", "TURNS", "exit_corner",
    "intersection_scene", "preserve_idm_class_attributes", "route_lane_indices", "scene_name",
]
