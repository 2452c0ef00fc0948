"""Geometry of the intersection: approaches, turns, lane sizes, routes through the box."""
from __future__ import annotations


from highway_env.road.lane import AbstractLane
from highway_env.vehicle.kinematics import Vehicle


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
