"""The agents' true controller in the lane-change scenes: a reactive reward maximiser.

Each agent i picks, at every control step (10 Hz), the constant acceleration a
from a small candidate set that maximises, over a short horizon (3 s),

    R^i(a) = Σ_τ φᵀ [ -|v(τ) - v̄|,  Σ_j d_sat(d_ij(τ)),  -‖x^i(τ) - x̄^i(τ)‖ ]

(the paper's reward, Sec. V, with the third feature a penalty as in DESIGN.md
item 6), subject to not running into a vehicle in front of it in its own lane.
Lateral control is highway-env's ``steering_control`` on its own lane,
recomputed every simulation sub-step; the agent never changes lane.

Everything is evaluated in closed form in the agent's lane frame (s along the
lane, l lateral), vectorised with numpy over agents (N), candidates (A), other
vehicles (J) and horizon steps (T):

- the agent under candidate a: s(τ) = s0 + v0 τ + ½ a τ², with the speed held
  in [0, v_max] (it stops rather than reverses), its lateral offset l0 held;
- every other vehicle, the ego included: constant velocity, its velocity
  projected on the agent's lane, its lateral motion stopped at the agent's lane
  centre (a car that cuts in does not go on through the agent);
- d_ij = |Δs| + κ · max(|Δl| - W, 0): the centre-to-centre distance along the
  lane plus κ times the side-to-side clearance of the bodies (W = 2 m wide).
  Centre distance along the lane, not the bumper gap: the bumper gap stays 0
  while two bodies overlap lengthwise, which would leave a car alongside no
  reason to brake or to speed up until it is a whole length clear. κ = 4
  makes a car at the centre of the next lane (2 m clearance) count 8 m
  further away, so it matters little while it stays in its lane and a lot
  once it noses in (and, through its extrapolated lateral speed, while it
  moves in): the defensive agent reacts to a cut-in, not to mere company.
  Saturated smoothly, d_sat(d) = d_max tanh(d / d_max), as in the ego's model
  (DESIGN.md item 6), so that far vehicles do not swamp the sum;
- vehicles behind the agent (now) count with ``rear_weight`` (0 by default),
  those ahead with 1. A departure from the paper's plain sum over j: braking
  moves an agent away from the cars ahead and towards the cars behind at the
  same rate, so with both counted a defensive agent with a follower 14 m back
  gained nothing by yielding to a car nosing in 6.5 m ahead (scene A.2's
  middle agent held its speed). A
  driver keeps its distance from what it could run into and leaves the gap
  behind it to its follower, as IDM does;
- x̄^i(τ): the agent's lane centre from its current position advanced at v̄.
  At v = v̄ the third feature penalises the longitudinal displacement ½|a|τ²
  that a manoeuvre causes (plus the constant lateral offset); below v̄ it
  pulls the agent back up to speed along with the first feature.

Why it yields or not: at v = v̄, braking by |a| costs (φ1 Στ + φ3 Σ½τ²)|a| and
gains φ2 Σ½τ² Σ_j d_sat'(d_j)|a| from the vehicles ahead (minus rear_weight
times that of those behind).
Over 3 s, for small |a|, the defensive φ = (0.2, 0.6, 0.2) brakes while
Σ d_sat' > 0.66 (one car ahead closer than d = 0.67 d_max = 8 m), the
aggressive (0.5, 0.25, 0.25) would need Σ d_sat' > 2.97, i.e. three cars
touching it, and in practice never yields. With the presets' 14 m spacing in
lane neither brakes for the others (a car 14 m ahead: Σ d_sat' = 0.32); a
defensive agent with one 14 m ahead also brakes for a car in the next lane up
to 5.6 m ahead of it (d < 13.6 m). With the default candidates (0.5 m/s²
apart) the first step, -0.5, pays off only closer: 7.25 m for one car in its
lane, 4.25 m for the car in the next lane.

Safety: a candidate that brings the agent within ``min_gap`` (bumper to bumper;
or closer than it is now, if it is already closer) of a vehicle ahead of it
whose body overlaps its own laterally *now* is infeasible; when none is
feasible the one that keeps the largest gap is taken. Without this an
aggressive agent would rear-end a defensive one that yields, or the ego once
it has merged. A car that only noses in is not yet a leader, so the aggressive
agent does not yield to it; one that has crossed the lane line ahead of it is
kept at the gap it took (the agent does not close in, nor brake flat out).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from ..config import CheckedConfig, ConfigError

#: φ of an aggressive agent (paper Sec. V-A): speed, distance, lane keeping.
PHI_AGGRESSIVE = (0.5, 0.25, 0.25)
#: φ of a defensive agent (paper Sec. V-A).
PHI_DEFENSIVE = (0.2, 0.6, 0.2)

#: Display colours (RGB): defensive agents blue, aggressive ones orange.
COLOR_DEFENSIVE = (100, 200, 255)
COLOR_AGGRESSIVE = (255, 160, 60)


def _default_candidates() -> tuple[float, ...]:
    return tuple(float(a) for a in np.arange(-5.0, 3.0 + 1e-9, 0.5))


@dataclass(frozen=True)
class DriverConfig(CheckedConfig):
    """How a :class:`RewardDriver` evaluates its candidate accelerations."""

    horizon: float = 3.0  # [s] look-ahead of the reward sum (T = horizon / dt steps)
    dt: float = 0.1  # [s] step of the reward sum
    # [m/s²] candidate constant accelerations, ascending; 0 must be one of them so
    # that a driver at v̄ with nobody near holds its speed exactly
    candidates: tuple[float, ...] = field(default_factory=_default_candidates)
    distance_cap: float = 12.0  # [m] d_max of d_sat(d) = d_max tanh(d / d_max)
    lateral_weight: float = 4.0  # κ [-], weight of the side-to-side clearance in d
    vehicle_length: float = Vehicle.LENGTH  # [m] L, body length of every vehicle
    vehicle_width: float = Vehicle.WIDTH  # [m] W, body width of every vehicle
    min_gap: float = 2.0  # [m] bumper gap to a leader in its lane the agent never plans below
    # [-] weight of the vehicles behind the agent now in its distance sum (those
    # ahead count 1). 0: a driver keeps its distance from what it could run into
    # and leaves the gap behind it to its follower, as IDM does; with 1 the car
    # behind cancels the one cutting in ahead, and a defensive agent with a
    # follower 14 m back did not yield to a car nosing in 6.5 m ahead, centre
    # to centre (A.2).
    rear_weight: float = 0.0
    max_speed: float = 40.0  # [m/s] speed cap (highway-env's Vehicle.MAX_SPEED)

    def check(self, path: str) -> None:
        steps = self.horizon / self.dt
        if self.dt <= 0 or self.horizon <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"{path}: horizon {self.horizon} s must be a positive multiple of dt {self.dt} s")
        c = np.asarray(self.candidates, dtype=float)
        if c.ndim != 1 or c.size == 0 or np.any(np.diff(c) <= 0) or not np.any(c == 0.0):
            raise ConfigError(f"{path}: candidates must be ascending, distinct and include 0")
        for name in ("distance_cap", "vehicle_length", "vehicle_width", "max_speed"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{path}: {name} must be positive")
        if self.lateral_weight < 0 or self.min_gap < 0:
            raise ConfigError(f"{path}: lateral_weight and min_gap must be non-negative")
        if not 0.0 <= self.rear_weight <= 1.0:
            raise ConfigError(f"{path}: rear_weight must be in [0, 1], got {self.rear_weight!r}")

    @property
    def steps(self) -> int:
        """T, the number of reward steps."""
        return int(round(self.horizon / self.dt))


def _candidate_motion(s0: np.ndarray, v0: np.ndarray, acc: np.ndarray, tau: np.ndarray, v_max: float):
    """Closed-form position and speed under constant acceleration with v held in [0, v_max].

    s0, v0: (N,); acc: (A,); tau: (T,) -> s, v: (N, A, T)
    """
    v0 = np.clip(v0, 0.0, v_max)[:, None]  # (N, 1)
    a = acc[None, :]  # (1, A)
    v_lim = np.where(a < 0, 0.0, v_max)  # (1, A) the bound the speed runs into
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hit = np.where(a != 0, (v_lim - v0) / a, np.inf)  # (N, A)
    t_hit = np.maximum(t_hit, 0.0)[..., None]
    tc = np.minimum(tau, t_hit)  # (N, A, T) time spent accelerating
    v_c = v0[..., None] + a[..., None] * tc
    s = s0[:, None, None] + v0[..., None] * tc + 0.5 * a[..., None] * tc * tc + (tau - tc) * v_c
    return s, v_c


def driver_features(state: np.ndarray, others: np.ndarray, others_mask: np.ndarray, cfg: DriverConfig,
                    v_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reward features of every candidate, and which candidates are safe.

    Everything is in each agent's own lane frame (s along the lane, l lateral).

    Args:
        state: (N, 3) the agents' [s, l, v] (v the speed along the lane) [m, m, m/s].
        others: (N, J, 4) every other vehicle's [s, l, v_s, v_l] in that agent's frame.
        others_mask: (N, J) bool, real entries of ``others``.
        cfg: driver settings.
        v_bar: (N,) desired speeds [m/s].
    Returns:
        features: (N, A, 3) summed [-|v - v̄|, Σ_j d_sat(d_ij), -‖x - x̄‖] per candidate.
        margin: (N, A) smallest bumper gap to a current leader over the horizon
            minus the gap required, min(min_gap, gap now) [m]; >= 0 is safe
            (+inf without a leader).
    """
    state = np.asarray(state, dtype=float)
    others = np.asarray(others, dtype=float)
    mask = np.asarray(others_mask, dtype=bool)
    acc = np.asarray(cfg.candidates, dtype=float)
    tau = cfg.dt * np.arange(1, cfg.steps + 1)  # (T,)
    s0, l0, v0 = state[:, 0], state[:, 1], state[:, 2]
    s, v = _candidate_motion(s0, v0, acc, tau, cfg.max_speed)  # (N, A, T)

    speed = -np.abs(v - np.asarray(v_bar, dtype=float)[:, None, None]).sum(-1)
    # x̄: the lane centre from here at v̄ (at the current speed instead, the lane
    # term would outweigh the speed term over 3 s and a driver that had yielded
    # would never speed up again: for φ1 = φ3 the two balance exactly)
    s_ref = s0[:, None, None] + np.asarray(v_bar, dtype=float)[:, None, None] * tau
    lane = -np.sqrt((s - s_ref) ** 2 + (l0 ** 2)[:, None, None]).sum(-1)

    # others at constant velocity: (N, J, T)
    os_ = others[..., 0:1] + others[..., 2:3] * tau
    dl0 = others[..., 1] - l0[:, None]  # (N, J)
    side = np.where(dl0 >= 0, 1.0, -1.0)[..., None]
    # lateral motion stops at the agent's centre line: |Δl| shrinks to 0, never flips side
    dl = np.maximum(side * (dl0[..., None] + others[..., 3:4] * tau), 0.0)  # (N, J, T)
    ds = os_[:, None] - s[:, :, None]  # (N, A, J, T)
    L, W = cfg.vehicle_length, cfg.vehicle_width
    d = np.abs(ds) + cfg.lateral_weight * np.maximum(dl[:, None] - W, 0.0)
    d_sat = cfg.distance_cap * np.tanh(d / cfg.distance_cap)
    # ahead / behind from where they are now, so a car's weight does not jump
    # between candidates or along the horizon
    weight = np.where(others[..., 0] >= s0[:, None], 1.0, cfg.rear_weight) * mask  # (N, J)
    dist = (d_sat * weight[:, None, :, None]).sum(axis=(-1, -2))

    # leaders: ahead and overlapping the agent's body laterally now. A leader
    # already closer than min_gap (one that has just cut in) must not get closer
    # still; demanding min_gap at once would only make the agent brake flat out.
    leader = mask & (np.abs(dl0) < W) & (others[..., 0] > s0[:, None])  # (N, J)
    gap0 = others[..., 0] - s0[:, None] - L  # (N, J) bumper gaps now
    need = np.minimum(cfg.min_gap, gap0)
    margin = np.where(leader[:, None, :, None], ds - L - need[:, None, :, None], np.inf).min(axis=(-1, -2))
    return np.stack([speed, dist, lane], axis=-1), margin


def choose_acceleration(state: np.ndarray, others: np.ndarray, others_mask: np.ndarray, phi: np.ndarray,
                        v_bar: np.ndarray, cfg: DriverConfig) -> np.ndarray:
    """Best safe candidate acceleration of each agent.

    Args: as :func:`driver_features`, plus phi (N, 3) the agents' weights.
    Returns:
        (N,) accelerations [m/s²].
    """
    feats, margin = driver_features(state, others, others_mask, cfg, v_bar)
    reward = np.einsum("nad,nd->na", feats, np.asarray(phi, dtype=float))
    safe = margin >= 0.0
    # no safe candidate: keep the largest gap instead (brake hardest, in practice)
    reward = np.where(safe, reward, -np.inf)
    best = np.where(safe.any(-1), reward.argmax(-1), margin.argmax(-1))
    return np.asarray(cfg.candidates, dtype=float)[best]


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
