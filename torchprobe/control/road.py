"""The ego's route through a highway-env road network, and its reference along it.

:class:`RouteTracker` holds the lanes the ego will drive, in order, and where it
is on them. The route is planned once per episode, as highway-env's own
``ControlledVehicle.plan_route_to`` does it (``road.network.shortest_path`` to a
destination node), or taken from the ego's ``route``; past its end (or without
one) the lanes continue as ``road.network.next_lane`` picks them. Lane ids left
open by the route (``None``) are resolved as highway-env resolves them: the same
id where the next road has as many lanes, else the lane nearest the end of the
current one.

Arc length σ [m] runs along those lanes, lane k covering its local s from
``enter[k]`` (where the route enters it: the projection of the previous lane's
end) to its length; σ is continuous where the lanes join. The ego's σ is
located each step on its current route lane, moving on to the next one once it
is past the end of this one, never back. On a road with several lanes the ego
follows the lane it is in (``vehicle.lane_index`` on the same road): a lane
change moves the route sideways, not σ.

:func:`route_reference_candidates` samples the lane centre lines at the positions
a speed profile reaches every dt, for each candidate target speed, straight
from highway-env's analytic lanes (``lane.position``, ``lane.heading_at``), so
a curved lane is followed exactly, not through a polyline. The profile slows
ahead of curves and lower speed limits (a backward pass over a speed cap
sampled every ``grid`` metres ahead), because the stock roads have curves the
planner cannot turn at the speed limit.

Shapes: C candidates, T horizon steps.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

LaneIndex = tuple


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def planned_roads(network, vehicle, destination: Optional[str] = None) -> list[tuple[str, str]]:
    """The roads (from, to) the ego means to drive, starting with its current one.

    Its own ``route`` (a ControlledVehicle's) if it has one and no ``destination``
    is given; else the shortest path to ``destination``; else only the current
    road (the lanes then continue as ``next_lane`` picks them).
    """
    here = tuple(vehicle.lane_index)
    if destination is None:
        route = list(getattr(vehicle, "route", None) or [])
        for i, idx in enumerate(route):
            if tuple(idx[:2]) == here[:2]:
                return [here[:2]] + [tuple(r[:2]) for r in route[i + 1:]]
        return [here[:2]]
    path = network.shortest_path(here[1], destination)
    roads = [here[:2]]
    roads += [(a, b) for a, b in zip(path[:-1], path[1:])]
    return roads


class RouteTracker:
    """The lanes ahead of the ego along its route, and its arc length σ on them.

    Args:
        network: ``road.network`` of the env.
        vehicle: the ego (its ``lane_index`` and ``position`` now).
        destination: a network node to drive to (see :func:`planned_roads`).
    """

    def __init__(self, network, vehicle, destination: Optional[str] = None):
        self.network = network
        self.roads = planned_roads(network, vehicle, destination)
        self.lanes: list[LaneIndex] = [tuple(vehicle.lane_index)]
        self.enter: list[float] = [0.0]
        self.start: list[float] = [0.0]  # σ where each lane begins
        self.road_of: list[Optional[int]] = [0]  # index into ``roads`` of each lane's road (None: past the plan)
        self.width: list[float] = []  # half-width of the blend across each join (``_join_width``)
        self.final = False  # the last lane has no successor
        self.k = 0
        self.sigma, self.lateral = self._local(0, vehicle.position)
        self.sigma0 = self.sigma

    # ------------------------------------------------------------------ lanes

    #: More lanes than any route needs (a guard against a network whose lanes loop back).
    MAX_LANES = 10_000

    def lane(self, k: int):
        return self.network.get_lane(self.lanes[k])

    def _length(self, k: int) -> float:
        """Route length covered by lane k (its own length past where the route enters it)."""
        return max(float(self.lane(k).length) - self.enter[k], 1e-3)

    def _extend(self) -> bool:
        """Append the next lane along the route; False at a dead end."""
        if self.final or len(self.lanes) >= self.MAX_LANES:
            self.final = True
            return False
        k = len(self.lanes) - 1
        cur, j = self.lanes[k], self.road_of[k]
        lane = self.lane(k)
        end = lane.position(lane.length, 0.0)
        rest = [(a, b, None) for a, b in self.roads[j + 1:]] if j is not None else []
        # highway-env's own choice (it pops nothing here: rest starts after the current road)
        nxt = tuple(self.network.next_lane(cur, route=rest or None, position=end))
        if nxt == cur:  # no road leaves the end of this lane
            self.final = True
            return False
        s_in, _ = self.network.get_lane(nxt).local_coordinates(end)
        self.lanes.append(nxt)
        self.enter.append(float(min(s_in, self.network.get_lane(nxt).length - 1e-3)))
        self.start.append(self.start[k] + self._length(k))
        self.road_of.append(j + 1 if rest and nxt[:2] == rest[0][:2] else None)
        return True

    def ensure(self, sigma_end: float) -> None:
        """Extend the lanes until they cover σ up to ``sigma_end`` (or a dead end)."""
        while self.start[-1] + self._length(len(self.lanes) - 1) < sigma_end and self._extend():
            pass

    def _local(self, k: int, position) -> tuple[float, float]:
        s, d = self.lane(k).local_coordinates(np.asarray(position, dtype=float))
        return self.start[k] + float(s) - self.enter[k], float(d)

    def _retarget(self, lane_index: LaneIndex, position) -> None:
        """The ego is in another lane of the same road: follow that lane from here on,
        keeping σ where it is."""
        k = self.k
        sigma, _ = self._local(k, position)
        s_new, _ = self.network.get_lane(lane_index).local_coordinates(np.asarray(position, dtype=float))
        self.lanes = self.lanes[:k] + [tuple(lane_index)]
        self.enter = self.enter[:k] + [float(s_new) - (sigma - self.start[k])]
        self.start = self.start[:k + 1]
        self.road_of = self.road_of[:k + 1]
        self.width = self.width[:k]  # join k leads into the lane that changed
        self.final = False

    # ------------------------------------------------------------------ the ego

    def update(self, vehicle) -> tuple[float, float]:
        """Locate the ego: σ [m] and its lateral offset [m] from its route lane."""
        pos = np.asarray(vehicle.position, dtype=float)
        here = tuple(vehicle.lane_index)
        if here[:2] == self.lanes[self.k][:2] and here != self.lanes[self.k]:
            self._retarget(here, pos)
        self.ensure(self.start[self.k] + self._length(self.k) + 1.0)
        while self.k + 1 < len(self.lanes):
            s, _ = self.lane(self.k).local_coordinates(pos)
            if s < self.lane(self.k).length:
                break
            self.k += 1
            self.ensure(self.start[self.k] + self._length(self.k) + 1.0)
            nxt = tuple(vehicle.lane_index)
            if nxt[:2] == self.lanes[self.k][:2] and nxt != self.lanes[self.k]:
                self._retarget(nxt, pos)
        self.sigma, _ = self._local(self.k, pos)
        self.lateral = self.offset(pos)
        return self.sigma, self.lateral

    @property
    def progress(self) -> float:
        """[m] distance travelled along the route since the tracker was made."""
        return self.sigma - self.sigma0

    @property
    def lane_index(self) -> LaneIndex:
        """The ego's current route lane."""
        return self.lanes[self.k]

    # ------------------------------------------------------------------ sampling

    def _join_width(self, j: int) -> float:
        """[m] half-length of the transition across join j (lane j-1 into lane j): 0
        where the lanes meet with the same heading, else 5x the gap plus 10x the
        heading change [rad], within [5, 15] m."""
        while len(self.width) <= j:
            i = len(self.width)
            if i == 0:
                self.width.append(0.0)
                continue
            a, b = self.lane(i - 1), self.lane(i)
            gap = float(np.linalg.norm(a.position(a.length, 0.0) - b.position(self.enter[i], 0.0)))
            turn = abs(float(_wrap(b.heading_at(self.enter[i]) - a.heading_at(a.length))))
            meet = gap < 0.05 and turn < 0.05
            self.width.append(0.0 if meet else float(np.clip(5.0 * gap + 10.0 * turn, 5.0, 15.0)))
        return self.width[j]

    def _on_lane(self, k: int, sigma: float) -> tuple[np.ndarray, float]:
        lane = self.lane(k)
        s = self.enter[k] + sigma - self.start[k]
        return np.asarray(lane.position(s, 0.0), dtype=float), float(lane.heading_at(s))

    def _centre(self, k: int, sigma: float) -> tuple[np.ndarray, float]:
        """Centre-line point and heading at σ (on lane k). Across a join where the
        lanes do not meet (the roundabout's entries and exits: the entry lane ends
        2 m outside the ring, 1 rad off its heading) a cubic Hermite curve from
        lane j-1 at σ_j - w to lane j at σ_j + w, both tangents matched."""
        for j in (k + 1, k):
            if not 0 < j < len(self.lanes):
                continue
            w = self._join_width(j)
            if w > 0 and abs(sigma - self.start[j]) < w:
                p0, h0 = self._on_lane(j - 1, self.start[j] - w)
                p1, h1 = self._on_lane(j, self.start[j] + w)
                u = (sigma - self.start[j] + w) / (2 * w)
                L = float(np.linalg.norm(p1 - p0))
                m0 = L * np.array([math.cos(h0), math.sin(h0)])
                m1 = L * np.array([math.cos(h1), math.sin(h1)])
                u2, u3 = u * u, u * u * u
                pos = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
                d = (6 * u2 - 6 * u) * p0 + (3 * u2 - 4 * u + 1) * m0 + (6 * u - 6 * u2) * p1 + (3 * u2 - 2 * u) * m1
                return pos, math.atan2(d[1], d[0])
        return self._on_lane(k, sigma)

    def sample(self, sigma: np.ndarray, lateral: Optional[np.ndarray] = None):
        """Positions (..., 2), headings (...) and speed limits (...) [m/s, inf where
        none] of the route at arc lengths ``sigma`` (...), offset by ``lateral``
        (...) [m] to the left of the heading (default 0).

        On a lane: highway-env's ``lane.position`` / ``lane.heading_at``; across
        a join where the lanes do not meet, a smooth transition (``_centre``).
        σ before the ego's lane is taken on it; past the last lane, that lane's
        geometry continues (exact for straight lanes and arcs)."""
        sigma = np.asarray(sigma, dtype=float)
        lat = np.zeros_like(sigma) if lateral is None else np.broadcast_to(np.asarray(lateral, float), sigma.shape)
        if sigma.size:
            self.ensure(float(sigma.max()) + 20.0)  # 20: the next lane too, for a transition (at most 15 m)
        starts = np.asarray(self.start)
        flat = sigma.ravel()
        ks = np.clip(np.searchsorted(starts, flat, side="right") - 1, self.k, len(self.lanes) - 1)
        pos = np.empty((flat.size, 2))
        head = np.empty(flat.size)
        limit = np.empty(flat.size)
        for i, (k, sg) in enumerate(zip(ks, flat)):
            pos[i], head[i] = self._centre(int(k), float(sg))
            lim = getattr(self.lane(int(k)), "speed_limit", None)
            limit[i] = math.inf if lim is None else float(lim)
        normal = np.stack([-np.sin(head), np.cos(head)], -1)
        pos = pos + lat.ravel()[:, None] * normal
        return pos.reshape(sigma.shape + (2,)), head.reshape(sigma.shape), limit.reshape(sigma.shape)

    def offset(self, position) -> float:
        """[m] signed offset of ``position`` from the route's centre line at the ego's σ
        (left of its heading positive)."""
        c, h, _ = self.sample(np.array([self.sigma]))
        n = np.array([-math.sin(h[0]), math.cos(h[0])])
        return float(n @ (np.asarray(position, dtype=float)[:2] - c[0]))


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def speed_cap(headings: np.ndarray, base: np.ndarray, spacing: float, max_lateral_accel: float,
              max_yaw_rate: float, decel: float) -> np.ndarray:
    """The highest speed [m/s] at each of G points ``spacing`` [m] apart from which
    the ego can still slow to every cap ahead at ``decel`` [m/s²].

    The cap at a point: ``base`` there (the desired speed or the speed limit), and
    the curvature κ there (heading change per metre, the larger of its two
    neighbouring segments) allows v κ <= max_yaw_rate and v² κ <= max_lateral_accel.
    headings, base: (G,). Returns (G,).
    """
    cap = np.asarray(base, dtype=float).copy()
    G = len(cap)
    if G > 1:
        seg = np.abs(_wrap(np.diff(headings))) / spacing
        kappa = np.maximum(np.append(seg, seg[-1]), np.insert(seg, 0, seg[0]))
        with np.errstate(divide="ignore"):
            cap = np.minimum(cap, np.minimum(max_yaw_rate / kappa, np.sqrt(max_lateral_accel / kappa)))
    for i in range(G - 2, -1, -1):  # backward pass: brake in time for what lies ahead
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * decel * spacing))
    return cap


def route_reference_candidates(tracker: RouteTracker, state: np.ndarray, horizon: int, dt: float,
                               desired_speed: Optional[float], fractions: Sequence[float], accel: float,
                               brake: float, lateral_time: float, max_lateral_accel: float,
                               max_yaw_rate: float, grid: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Candidate references along the route from the ego's position now.

    Candidate c's speed moves from the ego's speed towards ``fractions[c]`` times
    the desired speed, by at most ``accel`` [m/s²] per second, never above the
    curve / speed-limit cap (:func:`speed_cap`; by up to ``brake`` [m/s²] where the
    ego is faster than that already); its positions are the lane centre at the
    arc length reached, offset by the ego's lateral offset now easing to 0 over
    ``lateral_time`` [s] (smoothstep), heading the lane's.

    Args:
        tracker: located at the ego (``tracker.update(vehicle)`` this step).
        state: (4,) ego [x, y, heading, speed].
        desired_speed: [m/s] None: each lane's speed limit (a lane without one:
            the ego's speed, at least 1 m/s).
        grid: [m] spacing of the speed cap's points ahead.
    Returns:
        reference (C, T+1, 4) [x, y, heading, speed], heading continuous and its
        first within π of the ego's; cap (G,) the speed cap every ``grid`` m
        from the ego on (diagnostics).
    """
    v0 = max(float(state[3]), 0.0)
    # far enough to cover the horizon at the fastest speed it can reach, and to brake from it
    top = max(v0 + accel * horizon * dt, desired_speed or 0.0, 1.0)
    ahead = top * horizon * dt + top * top / (2.0 * accel) + 10.0
    G = int(math.ceil(ahead / grid)) + 1
    s_grid = tracker.sigma + grid * np.arange(G)
    _, h_grid, lim_grid = tracker.sample(s_grid)
    if desired_speed is None:
        base = np.where(np.isfinite(lim_grid), lim_grid, max(v0, 1.0))
    else:
        base = np.full(G, float(desired_speed))
    allow = speed_cap(h_grid, base, grid, max_lateral_accel, max_yaw_rate, accel)
    fr = np.asarray(list(fractions), dtype=float)
    v = np.full(len(fr), v0)
    sig = np.full(len(fr), tracker.sigma)
    speeds, sigmas = [v.copy()], [sig.copy()]
    for _ in range(horizon):
        at_allow = np.interp(sig, s_grid, allow)
        target = np.minimum(fr * np.interp(sig, s_grid, base), at_allow)
        down = np.where(v > at_allow + 1e-9, brake, accel)
        nv = np.maximum(v + np.clip(target - v, -down * dt, accel * dt), 0.0)
        sig = sig + 0.5 * (v + nv) * dt
        v = nv
        speeds.append(v.copy())
        sigmas.append(sig.copy())
    S = np.stack(sigmas, -1)  # (C, T+1)
    t = np.arange(horizon + 1) * dt
    d = tracker.lateral * (1.0 - smoothstep(t / max(lateral_time, 1e-9)))  # (T+1,)
    pos, head, _ = tracker.sample(S, np.broadcast_to(d, S.shape))
    head = np.unwrap(head, axis=-1)
    head = head + 2 * np.pi * np.round((float(state[2]) - head[:, :1]) / (2 * np.pi))
    ref = np.concatenate([pos, head[..., None], np.stack(speeds, -1)[..., None]], axis=-1)
    return ref, allow
