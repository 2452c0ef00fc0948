"""Raw arrays of a scene observation read from a running highway-env env.

:func:`observe` returns, for one env (B = 1), numpy arrays for exactly the fields
of ``torchprobe.observation.SceneObservation`` / ``AgentLanes``, without
importing that module:

    history       (B, N, H, 4) float64  [x, y, heading, speed] of each agent, oldest first,
                                        index H-1 = now; zeros where masked
    history_mask  (B, N, H)    bool     which history entries are real
    agent_mask    (B, N)       bool     which agent slots hold a vehicle now
    ego           (B, 4)       float64  the ego's [x, y, heading, speed]
    lanes:
      centerlines (B, N, C=3, P, 2) float64  points along each candidate lane, from
                                        the agent's own longitudinal position forward,
                                        ``lane_spacing`` apart; order keep, left, right
      widths      (B, N, C)    float64  lane width at the agent [m]
      mask        (B, N, C)    bool     which candidate lanes exist
    dt            float                 history step [s] (the control step)

"Left" is by default the lane with the next lower index on the same road
segment (highway-env's LANE_LEFT: lower y, drawn above; so the top lane has no
left), "right" the next higher. ``left_lane_offset=+1`` swaps them, for the
convention "left = positive lateral offset" (counter-clockwise from the driving
direction in the x-y frame, drawn below in highway-env).
Headings are wrapped to [-π, π). A vehicle with a planned route (highway-env's
``route``, as the intersection's IDM vehicles have) gets its 'keep' points along
that route, through its turn; otherwise lane points past a lane's end continue
its geometry (exact on the straight road). :func:`stack_observations` concatenates several along B, padding N.

A :class:`HistoryBuffer` keeps the last H states per agent. Agents keep their
slot for as long as they are on the road (by identity), new ones take the first
free slot, and a vehicle that leaves frees its slot and its history. With more
vehicles on the road than slots, the ones nearest the ego are kept (the others
are treated as absent: their slot and history are freed). Call
:func:`observe` once per control step (it records the current states unless
it has already seen this simulation step); a new episode (a new ``road``
object after ``reset``) clears the buffer by itself.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

#: Candidate lanes per agent, in this order.
LANE_ORDER = ("keep", "left", "right")


def vehicle_state(v) -> np.ndarray:
    """[x, y, heading wrapped to [-π, π), speed] of a highway-env vehicle, float64 (4,)."""
    h = (float(v.heading) + np.pi) % (2 * np.pi) - np.pi
    return np.array([v.position[0], v.position[1], h, v.speed], dtype=float)


class HistoryBuffer:
    """The last ``length`` states [x, y, heading, speed] of up to ``num_agents`` agents.

    Shapes: N = num_agents slots, H = length entries, oldest first.
    """

    def __init__(self, num_agents: int, length: int):
        if num_agents < 0 or length < 1:
            raise ValueError(f"HistoryBuffer: need num_agents >= 0 and length >= 1, got {num_agents}, {length}")
        self.num_agents = int(num_agents)
        self.length = int(length)
        self.clear()

    def clear(self) -> None:
        """Forget everything (start of an episode)."""
        self._states = np.zeros((self.num_agents, self.length, 4))
        self._mask = np.zeros((self.num_agents, self.length), dtype=bool)
        self._slots: list[Optional[object]] = [None] * self.num_agents
        self._road = None
        self._sim_step: Optional[int] = None

    @property
    def vehicles(self) -> list:
        """The vehicle in each slot now (None where empty)."""
        return list(self._slots)

    def record(self, vehicles: Sequence, ego=None) -> None:
        """Append one entry: the current state of each vehicle in ``vehicles``.

        Vehicles already in a slot keep it; new ones take the first free slot
        (in the order given); slots whose vehicle is absent are freed. With more
        vehicles than slots only the ``num_agents`` nearest to ``ego`` (a vehicle
        or an (x, y) position; None: the first ones in the order given) count as
        present; dense traffic never raises.
        """
        present = nearest_vehicles(vehicles, ego, self.num_agents)
        kept = [any(v is s for v in present) for s in self._slots]
        for i, keep in enumerate(kept):
            if not keep and self._slots[i] is not None:
                self._slots[i] = None
                self._mask[i] = False
        for v in present:
            if any(v is s for s in self._slots):
                continue
            free = self._slots.index(None)  # there is one: at most num_agents are present
            self._slots[free] = v
            self._mask[free] = False
        self._states = np.roll(self._states, -1, axis=1)
        self._mask = np.roll(self._mask, -1, axis=1)
        self._states[:, -1] = 0.0
        self._mask[:, -1] = False
        for i, v in enumerate(self._slots):
            if v is not None:
                self._states[i, -1] = vehicle_state(v)
                self._mask[i, -1] = True

    def record_env(self, env) -> bool:
        """Record the env's agents unless this simulation step is recorded already.

        A new road object (the env was reset) clears the buffer first.
        Returns whether an entry was added.
        """
        env = getattr(env, "unwrapped", env)
        if env.road is not self._road:
            self.clear()
            self._road = env.road
        step = int(getattr(env, "steps", 0))
        if self._sim_step == step:
            return False
        self.record(agent_vehicles(env), ego=env.vehicle)
        self._sim_step = step
        return True

    def backfill(self, dt: float) -> None:
        """Fill the empty entries before each agent's oldest recorded one by running
        that state backwards at constant velocity, ``dt`` [s] apart: the agent is
        taken to have driven steadily before it was first seen (true of vehicles a
        scene spawns at a steady speed; the predictor then starts with a full
        history instead of a single point)."""
        for i, v in enumerate(self._slots):
            if v is None or not self._mask[i].any():
                continue
            first = int(np.argmax(self._mask[i]))
            x, y, th, sp = self._states[i, first]
            back = (first - np.arange(first))[:, None] * dt  # (first, 1) seconds before it
            step = sp * np.array([np.cos(th), np.sin(th)])
            self._states[i, :first] = [x, y, th, sp]
            self._states[i, :first, :2] -= back * step
            self._mask[i, :first] = True

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """history (N, H, 4), history_mask (N, H), agent_mask (N,) (copies)."""
        occupied = np.array([s is not None for s in self._slots], dtype=bool)
        return self._states.copy(), self._mask.copy(), occupied


def nearest_vehicles(vehicles: Sequence, ego, count: int) -> list:
    """At most ``count`` of ``vehicles``: all of them when there are no more, else the
    ``count`` nearest to ``ego`` (a vehicle or an (x, y) position; None: the first
    ``count``), in the order given."""
    present = list(vehicles)
    if len(present) <= count:
        return present
    if ego is None:
        return present[:count]
    centre = np.asarray(getattr(ego, "position", ego), dtype=float)[:2]
    dist = [float(np.hypot(*(np.asarray(v.position, dtype=float)[:2] - centre))) for v in present]
    keep = set(sorted(range(len(present)), key=dist.__getitem__)[:count])
    return [v for i, v in enumerate(present) if i in keep]


def agent_vehicles(env) -> list:
    """The env's agents in a stable order: ``env.agents`` if it has them, else every
    vehicle on the road but the ego, in road order."""
    env = getattr(env, "unwrapped", env)
    agents = getattr(env, "agents", None)
    if agents is not None:
        return list(agents)
    return [v for v in env.road.vehicles if v is not env.vehicle]


def _route_from_here(vehicle) -> list:
    """The part of a vehicle's planned route (highway-env's ``ControlledVehicle.route``,
    lane indices) from its current lane on, starting with the current lane itself;
    [] for vehicles without a route."""
    route = list(getattr(vehicle, "route", None) or [])
    here = tuple(vehicle.lane_index)
    for i, idx in enumerate(route):
        if tuple(idx[:2]) == here[:2]:
            return [here] + route[i + 1:]
    return [here] + route if route else []


def _resolve_route(network, route: list) -> list:
    """``route`` with every lane id left open (None) resolved as highway-env's
    ``next_lane`` resolves it: the same id where the next road has as many lanes,
    else the lane nearest the end of the one before. (``position_heading_along_route``
    would take the current lane's id on every road, out of range where a road has
    fewer lanes: a two-lane roundabout ring into its one-lane exit.)"""
    out = [tuple(route[0])]
    for nxt in route[1:]:
        if nxt[2] is not None:
            out.append(tuple(nxt))
            continue
        _from, _to, _id = out[-1]
        lane = network.get_lane(out[-1])
        try:
            next_id, _ = network.next_lane_given_next_road(_from, _to, _id, nxt[1], None,
                                                           lane.position(lane.length, 0.0))
        except (KeyError, IndexError):
            next_id = 0
        out.append((nxt[0], nxt[1], next_id))
    return out


def _points_along(lane, s0: float, points: int, spacing: float):
    """``lane.position(s0 + k spacing, 0)`` for k < points, (P, 2); on a straight lane one
    numpy expression with the same arithmetic (bit for bit), as it runs for every agent
    and lane at every step."""
    from highway_env.road.lane import StraightLane

    if type(lane) is StraightLane:  # the exact class: a subclass may move its points otherwise
        s = s0 + np.arange(points) * spacing
        return lane.start + s[:, None] * lane.direction + 0.0 * lane.direction_lateral
    return [lane.position(s0 + k * spacing, 0.0) for k in range(points)]


def candidate_lanes(network, vehicle, points: int, spacing: float, left_lane_offset: int = -1):
    """Keep / left / right lanes of one vehicle.

    A vehicle with a planned route (highway-env's IDM vehicles at the intersection)
    gets its 'keep' points along that route, through the turn it is about to take;
    others along their current lane, continued past its end.

    left_lane_offset: lane-index offset of the "left" lane (-1 or +1); "right" is the other.
    Returns centerlines (C=3, P, 2), widths (C,), mask (C,).
    """
    if left_lane_offset not in (-1, 1):
        raise ValueError(f"left_lane_offset: expected -1 or +1, got {left_lane_offset!r}")
    centre = np.zeros((3, points, 2))
    widths = np.zeros(3)
    mask = np.zeros(3, dtype=bool)
    _from, _to, _id = vehicle.lane_index
    n_lanes = len(network.graph[_from][_to])
    for c, lane_id in enumerate((_id, _id + left_lane_offset, _id - left_lane_offset)):
        if not 0 <= lane_id < n_lanes:
            continue
        lane = network.get_lane((_from, _to, lane_id))
        s0, _ = lane.local_coordinates(vehicle.position)
        route = _route_from_here(vehicle) if c == 0 else []
        if len(route) > 1:
            route = _resolve_route(network, route)
            centre[c] = [network.position_heading_along_route(route, s0 + k * spacing, 0.0, vehicle.lane_index)[0]
                         for k in range(points)]
        else:
            centre[c] = _points_along(lane, s0, points, spacing)
        widths[c] = lane.width_at(s0)
        mask[c] = True
    return centre, widths, mask


def observe(env, history_buffer: HistoryBuffer, *, lane_points: int = 12, lane_spacing: float = 4.0,
            left_lane_offset: int = -1, record: bool = True, slots: Optional[Sequence[Optional[int]]] = None) -> dict:
    """The scene-observation arrays of one env (B = 1); see the module docstring.

    Args:
        env: a highway-env env (wrapped or not).
        history_buffer: the agents' history; N and H come from it.
        lane_points: P, points per candidate lane.
        lane_spacing: distance between lane points [m].
        left_lane_offset: lane-index offset of the "left" candidate (see the
            module docstring): -1 highway-env's LANE_LEFT, +1 positive lateral.
        record: record the current states into the buffer first (once per
            simulation step; a repeated call in the same step does not add one).
        slots: which buffer slots make the observation's agents, in order (N =
            len(slots); a None entry is a padding agent); default every slot.
            A buffer that tracks more vehicles than the planner takes uses it
            to pass on a few of them.
    Returns:
        dict with history, history_mask, agent_mask, ego, lanes (dict with
        centerlines, widths, mask), dt.
    """
    u = getattr(env, "unwrapped", env)
    if record:
        history_buffer.record_env(u)
    history, history_mask, agent_mask = history_buffer.arrays()
    vehicles = history_buffer.vehicles
    if slots is not None:
        pick = [-1 if j is None else int(j) for j in slots]
        if any(not -1 <= j < history_buffer.num_agents for j in pick):
            raise ValueError(f"observe: slots must be None or in [0, {history_buffer.num_agents}), got {list(slots)}")
        real = np.array([j >= 0 for j in pick], dtype=bool)
        idx = np.array([max(j, 0) for j in pick], dtype=int)
        history = np.where(real[:, None, None], history[idx], 0.0) if len(idx) else history[:0]
        history_mask = (history_mask[idx] & real[:, None]) if len(idx) else history_mask[:0]
        agent_mask = (agent_mask[idx] & real) if len(idx) else agent_mask[:0]
        vehicles = [vehicles[j] if j >= 0 else None for j in pick]
    N, P = len(vehicles), int(lane_points)
    centre = np.zeros((N, 3, P, 2))
    widths = np.zeros((N, 3))
    lmask = np.zeros((N, 3), dtype=bool)
    for i, v in enumerate(vehicles):
        if v is not None:
            centre[i], widths[i], lmask[i] = candidate_lanes(u.road.network, v, P, lane_spacing, left_lane_offset)
    return {
        "history": history[None],
        "history_mask": history_mask[None],
        "agent_mask": agent_mask[None],
        "ego": vehicle_state(u.vehicle)[None],
        "lanes": {"centerlines": centre[None], "widths": widths[None], "mask": lmask[None]},
        "dt": 1.0 / float(u.config["policy_frequency"]),
    }


def stack_observations(observations: Sequence[dict]) -> dict:
    """Concatenate :func:`observe` outputs along B, padding N with masked agents.

    All must share H, P and dt.
    """
    if not observations:
        raise ValueError("stack_observations: nothing to stack")
    dts = {float(o["dt"]) for o in observations}
    if len(dts) != 1:
        raise ValueError(f"stack_observations: different dt {sorted(dts)}")
    n_max = max(o["history"].shape[1] for o in observations)

    def pad(a: np.ndarray) -> np.ndarray:
        extra = n_max - a.shape[1]
        if extra == 0:
            return a
        widths = [(0, 0)] * a.ndim
        widths[1] = (0, extra)
        return np.pad(a, widths)

    cat = lambda get: np.concatenate([pad(get(o)) for o in observations], axis=0)  # noqa: E731
    return {
        "history": cat(lambda o: o["history"]),
        "history_mask": cat(lambda o: o["history_mask"]),
        "agent_mask": cat(lambda o: o["agent_mask"]),
        "ego": np.concatenate([o["ego"] for o in observations], axis=0),
        "lanes": {k: cat(lambda o, k=k: o["lanes"][k]) for k in ("centerlines", "widths", "mask")},
        "dt": dts.pop(),
    }
