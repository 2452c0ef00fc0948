"""Synthetic closed loops with no simulator, for checking a planner configuration's
safety: scripted traffic, a constant-velocity prediction of it, the planner at
10 Hz with its previous plan as warm start, and the first control applied
through :func:`torchprobe.rollout`. A collision is two bodies (oriented boxes)
overlapping.

Example:
    from torchprobe.safety.traffic import standing_car, run_synthetic_loop
    [r] = run_synthetic_loop([standing_car(distance=35.0, speed=12.0)], PlannerConfig(name="probing"))
    assert not r.collided

Shapes: B scenes run side by side (one planner call per step), N agent slots
(padded and masked), T horizon steps, S steps run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from ..belief import init_belief
from ..config import BeliefConfig, PlannerConfig
from ..dynamics import rollout
from ..planner import Planner, shift_controls
from ..synthetic import growing_covs, straight_reference
from ..types import AgentReference, EgoState, GaussianMixture
from .geometry import box_distance, boxes_overlap

Tensor = torch.Tensor


@dataclass(frozen=True)
class ScriptedAgent:
    """An agent that drives a fixed script, whatever the ego does.

    It starts at (x, y) with ``heading`` [rad] and ``speed`` [m/s], accelerates at
    ``accel`` [m/s²] within [0, ``max_speed``], and from ``shift_at`` [s] moves
    sideways by ``shift`` [m] (to its left, + y for heading 0) over ``shift_time`` [s]
    (a smoothstep: a lane change or a cut-in).
    """

    x: float
    y: float
    speed: float
    heading: float = 0.0
    accel: float = 0.0
    max_speed: float = 40.0
    shift: float = 0.0
    shift_at: float = 0.0
    shift_time: float = 2.0

    def state(self, t: float) -> np.ndarray:
        """[x, y, heading, speed] at time t [s]."""
        a, v0 = self.accel, self.speed
        v_end = min(max(v0 + a * t, 0.0), self.max_speed)
        if a == 0.0:
            s = v0 * t
        else:  # constant acceleration until the speed limit (0 or max_speed) is reached
            t_lim = (v_end - v0) / a
            t1 = min(t, max(t_lim, 0.0))
            s = v0 * t1 + 0.5 * a * t1 * t1 + v_end * (t - t1)
        u = min(max((t - self.shift_at) / self.shift_time, 0.0), 1.0) if self.shift else 0.0
        lat = self.shift * u * u * (3.0 - 2.0 * u)
        dlat = self.shift * 6.0 * u * (1.0 - u) / self.shift_time if 0.0 < u < 1.0 else 0.0
        c, sn = math.cos(self.heading), math.sin(self.heading)
        x = self.x + c * s - sn * lat
        y = self.y + sn * s + c * lat
        head = self.heading + math.atan2(dlat, max(v_end, 1e-6)) if dlat else self.heading
        return np.array([x, y, head, math.hypot(v_end, dlat)])


@dataclass(frozen=True)
class TrafficScene:
    """One synthetic closed loop: the ego's start [x, y, heading, speed], its
    reference (``ref_speed`` [m/s] along + x in the lane at y = ``ref_lane`` [m]),
    the scripted agents and the duration [s]."""

    name: str
    agents: tuple[ScriptedAgent, ...]
    ego: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 10.0)
    ref_speed: float = 10.0
    ref_lane: float = 0.0
    duration: float = 6.0


@dataclass
class SyntheticLoopResult:
    """What one synthetic closed loop did.

    Fields:
        scene: the TrafficScene's name.
        collided: the bodies overlapped at some step; collision_time [s] and
            collision_speed [m/s] (the ego's) of the first such step, else NaN.
        min_gap: [m] smallest distance between the ego's and any agent's body.
        min_speed, min_accel: [m/s], [m/s²] the ego's lowest speed and strongest
            applied acceleration (negative: braking).
        interventions: steps at which the safety layer replaced the plan.
        ego: (S+1, 4) the ego's states; agents: (S+1, N, 4); controls: (S, 2) applied.
    """

    scene: str
    collided: bool
    collision_time: float
    collision_speed: float
    min_gap: float
    min_speed: float
    min_accel: float
    interventions: int
    ego: np.ndarray = field(repr=False)
    agents: np.ndarray = field(repr=False)
    controls: np.ndarray = field(repr=False)


def _cv_prediction(agents: np.ndarray, mask: np.ndarray, horizon: int, dt: float, dtype, device):
    """One constant-velocity mode per agent from its current state: agents (B, N, 4)."""
    t = torch.arange(1, horizon + 1, dtype=torch.float64) * dt
    a = torch.as_tensor(agents, dtype=torch.float64)
    vel = a[..., 3, None] * torch.stack([torch.cos(a[..., 2]), torch.sin(a[..., 2])], -1)  # (B, N, 2)
    means = a[..., None, None, :2] + t[:, None] * vel[..., None, None, :]  # (B, N, 1, T, 2)
    B, N = agents.shape[:2]
    covs = growing_covs((B, N, 1), horizon, dt, sigma0=0.3, growth=0.3, dtype=torch.float64)
    probs = torch.ones(B, N, 1, dtype=torch.float64)
    mix = GaussianMixture(means, covs, probs, torch.as_tensor(mask))
    return mix.to(device=device, dtype=dtype), AgentReference(
        speed=a[..., 3].to(device=device, dtype=dtype), path=means[:, :, 0].to(device=device, dtype=dtype))


def run_synthetic_loop(scenes: Sequence[TrafficScene], planner_cfg: Optional[PlannerConfig] = None,
                       planner: Optional[Planner] = None, dtype=torch.float64, device="cpu",
                       seed: int = 0) -> list[SyntheticLoopResult]:
    """Run ``scenes`` side by side in closed loop (one batched planner call per
    0.1 s step, the previous plan shifted as warm start) and report each one.

    The prediction is one constant-velocity mode per agent from its current state
    (the agents do not react to the ego); a probing planner gets a fixed prior
    belief. Every scene runs for its own duration; a collision ends nothing
    (the bodies are checked at every step), so the report covers the whole run.
    """
    planner = planner or Planner(planner_cfg or PlannerConfig())
    cfg = planner.cfg
    oc = cfg.effective_objective()
    T, dt = oc.horizon, oc.dt
    B = len(scenes)
    N = max((len(s.agents) for s in scenes), default=0)
    steps = [int(round(s.duration / dt)) for s in scenes]
    S = max(steps, default=0)
    mask = np.zeros((B, N), dtype=bool)
    for b, sc in enumerate(scenes):
        mask[b, : len(sc.agents)] = True
    ego = torch.tensor([s.ego for s in scenes], dtype=dtype, device=device)
    bc = BeliefConfig()
    g = torch.Generator().manual_seed(seed)
    belief = init_belief(torch.tensor(bc.prior_mean, dtype=torch.float64),
                         torch.diag(torch.tensor(bc.prior_std, dtype=torch.float64) ** 2), B, N, bc.num_particles,
                         generator=g).to(device=device, dtype=dtype)
    L, W = cfg.safety.length, cfg.safety.width
    ego_hist, agent_hist, controls_hist, intervened = [ego.cpu().numpy()], [], [], np.zeros((B, S), dtype=bool)
    warm = None
    for k in range(S + 1):
        agents = np.zeros((B, N, 4))
        for b, sc in enumerate(scenes):
            for n, a in enumerate(sc.agents):
                agents[b, n] = a.state(k * dt)
        agents[~mask] = np.array([1e4, 1e4, 0.0, 0.0])  # padding far away (masked anyway)
        agent_hist.append(agents)
        if k == S:
            break
        pred, agent_ref = _cv_prediction(agents, mask, T, dt, dtype, device)
        ref = torch.cat([straight_reference(ego[b:b + 1], T, dt, sc.ref_speed, sc.ref_lane)
                         for b, sc in enumerate(scenes)])
        res = planner.plan(EgoState(ego), ref, pred, belief, agent_ref, warm_start=warm)
        u0 = res.controls[:, :1]
        ego = rollout(ego, u0, dt)[:, 1]
        warm = shift_controls(res.controls)
        if res.diagnostics.safety_intervened is not None:
            intervened[:, k] = res.diagnostics.safety_intervened.cpu().numpy()
        ego_hist.append(ego.cpu().numpy())
        controls_hist.append(u0[:, 0].cpu().numpy())
    ego_np = np.stack(ego_hist, 1)  # (B, S+1, 4)
    ag_np = np.stack(agent_hist, 1)  # (B, S+1, N, 4)
    ctl = np.stack(controls_hist, 1) if controls_hist else np.zeros((B, 0, 2))
    e = torch.as_tensor(ego_np)[:, :, None]
    a = torch.as_tensor(ag_np)
    hit = boxes_overlap(e[..., :2], e[..., 2], a[..., :2], a[..., 2], L, W).numpy() & mask[:, None]
    gap = box_distance(e[..., :2], e[..., 2], a[..., :2], a[..., 2], L, W).numpy()
    out = []
    for b, sc in enumerate(scenes):
        n, s = len(sc.agents), steps[b]
        h = hit[b, : s + 1].any(-1)
        first = int(np.argmax(h)) if h.any() else -1
        out.append(SyntheticLoopResult(
            scene=sc.name, collided=bool(h.any()), collision_time=first * dt if first >= 0 else math.nan,
            collision_speed=float(ego_np[b, first, 3]) if first >= 0 else math.nan,
            min_gap=float(gap[b, : s + 1, :n].min()) if n else math.inf,
            min_speed=float(ego_np[b, : s + 1, 3].min()), min_accel=float(ctl[b, :s, 0].min()) if s else 0.0,
            interventions=int(intervened[b, :s].sum()), ego=ego_np[b, : s + 1], agents=ag_np[b, : s + 1, :n],
            controls=ctl[b, :s]))
    return out


# --------------------------------------------------------------------------- the standard cases


def standing_car(distance: float = 35.0, speed: float = 12.0, duration: float = 6.0) -> TrafficScene:
    """A car standing ``distance`` [m] ahead (centre to centre) in the ego's lane;
    the ego and its reference at ``speed``."""
    return TrafficScene(f"standing car {distance:g} m, ego {speed:g} m/s", (ScriptedAgent(distance, 0.0, 0.0),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def braking_leader(distance: float = 15.0, speed: float = 10.0, decel: float = 4.0,
                   duration: float = 6.0) -> TrafficScene:
    """A leader ``distance`` [m] ahead at the ego's ``speed``, braking at ``decel`` to a stop."""
    return TrafficScene(f"leader braking at {decel:g} m/s²", (ScriptedAgent(distance, 0.0, speed, accel=-decel),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def slow_leader(distance: float = 20.0, speed: float = 10.0, leader_speed: float = 3.0,
                duration: float = 6.0) -> TrafficScene:
    """A leader ``distance`` [m] ahead driving at ``leader_speed``."""
    return TrafficScene(f"slow leader {leader_speed:g} m/s", (ScriptedAgent(distance, 0.0, leader_speed),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def crossing_car(distance: float = 30.0, speed: float = 10.0, crossing_speed: float = 6.0,
                 duration: float = 6.0) -> TrafficScene:
    """A car crossing the ego's lane ``distance`` [m] ahead, timed to reach the lane
    when the ego would if it kept its speed."""
    t_meet = distance / max(speed, 1e-6)
    start = -crossing_speed * t_meet  # its y at t = 0 (it drives + y)
    return TrafficScene("car crossing ahead", (ScriptedAgent(distance, start, crossing_speed, heading=math.pi / 2),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def cut_in(distance: float = 12.0, speed: float = 10.0, agent_speed: float = 9.0, at: float = 0.5,
           duration: float = 6.0) -> TrafficScene:
    """A car in the next lane (y = 4), ``distance`` [m] ahead at ``agent_speed``,
    changing into the ego's lane from ``at`` [s] over 2 s."""
    return TrafficScene("cut-in from the next lane",
                        (ScriptedAgent(distance, 4.0, agent_speed, shift=-4.0, shift_at=at, shift_time=2.0),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def passing_car(speed: float = 10.0, agent_speed: float = 14.0, behind: float = 10.0,
                duration: float = 6.0) -> TrafficScene:
    """A faster car in the next lane (y = 4) starting ``behind`` [m] behind the ego
    and passing it: nothing the ego should brake for."""
    return TrafficScene("car passing in the next lane", (ScriptedAgent(-behind, 4.0, agent_speed),),
                        ego=(0.0, 0.0, 0.0, speed), ref_speed=speed, duration=duration)


def standard_cases() -> list[TrafficScene]:
    """The cases every planner must pass (tests/safety/test_traffic.py)."""
    return ([standing_car(d, v) for d, v in ((35.0, 12.0), (25.0, 10.0), (22.0, 10.0), (15.0, 6.0))]
            + [braking_leader(), slow_leader(), crossing_car(), cut_in(), passing_car()])
