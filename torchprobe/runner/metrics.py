"""Per-episode metrics of the closed loop (paper Tables II/III) and the result record.

All inputs are numpy arrays of one episode with S control steps taken, indexed
by step 0..S (0 = the state after reset, s = the state after the s-th action),
at dt = 0.1 s:

    ego            (S+1, 4)     [x, y, heading, speed]
    agents         (S+1, N, 4)  the agents' states (agent index 0 = trailing, "vehicle 1")
    agent_mask     (N,)         real agents (padding slots False)
    in_target_lane (S+1,)       the ego's whole body inside the target lane (env info)
    crashed        (S+1,)       the ego has collided (env info)

Definitions:

- success: the ego's whole body is inside the target lane at some step of the
  episode, and it never collides (a crash ends the episode).
- collision: crashed at any step.
- time_to_merge [s]: time of the first step with ``in_target_lane``; NaN if never.
- gap_ahead / gap_behind [m]: at that step, bumper-to-bumper distance along x to
  the nearest agent in the target lane ahead of / behind the ego
  (``|Δx| - vehicle_length``, both vehicles ``vehicle_length`` long); NaN where
  there is none. ``merged_behind`` / ``merged_ahead_of`` are those agents'
  indices (-1 where there is none): the ego merged in front of ``merged_ahead_of``.
- mean_speed [m/s]: mean ego speed over steps 0..S.
- mean_jerk [m/s³]: mean |Δa|/dt of the executed acceleration a = Δv/dt (speeds
  measured at each step, so model mismatch and speed clamping are included);
  mean_angular_jerk [rad/s²]: the same for the executed yaw rate Δθ/dt (heading
  differences wrapped). Pass ``controls (S, 2)`` to use commanded values instead.
- min_distance [m]: smallest centre-to-centre distance to any real agent.
- min_gap [m]: smallest exact distance between the ego's body and any real
  agent's body over steps 0..S, both oriented boxes ``vehicle_length`` x
  :data:`VEHICLE_WIDTH` at their poses (0 where they overlap); NaN without a
  real agent. Agents that have left the scene (non-finite rows) are skipped.
- min_ttc [s]: smallest time to collision over steps 0..S and real agents:
  the box gap over the closing speed along the line of centres,
  ``-d|p_i - p_ego|/dt = -(p_i - p_ego)·(v_i - v_ego) / |p_i - p_ego|`` with
  v = speed (cos heading, sin heading) at that step, taken only where the
  closing speed exceeds :data:`MIN_CLOSING_SPEED`; 0 where the boxes overlap
  (whatever the closing speed); inf where no pair is ever closing; NaN without
  a real agent. A results line stores inf as null (JSON has no inf), and
  :func:`result_from_dict` reads a null ``min_ttc`` back as inf where
  ``min_gap`` is finite (there were agents) and as NaN otherwise, so the
  round trip is exact.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Optional

import numpy as np
import torch

from ..safety.geometry import box_distance

#: [m] body width of every vehicle (highway-env's Vehicle.WIDTH).
VEHICLE_WIDTH = 2.0
#: [m/s] closing speeds up to this do not count towards min_ttc (near-parallel
#: traffic would give huge, meaningless times).
MIN_CLOSING_SPEED = 0.1


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _mean_abs(x: np.ndarray) -> float:
    return float(np.mean(np.abs(x))) if x.size else math.nan


def jerk_metrics(ego: np.ndarray, dt: float, controls: Optional[np.ndarray] = None) -> tuple[float, float]:
    """(mean |longitudinal jerk| [m/s³], mean |d yaw rate / dt| [rad/s²]) of an ego
    trajectory ``ego (S+1, 4)`` (or of commanded ``controls (S, 2)`` [a, ω])."""
    if controls is not None:
        accel, yaw_rate = np.asarray(controls[:, 0], float), np.asarray(controls[:, 1], float)
    else:
        ego = np.asarray(ego, float)
        accel = np.diff(ego[:, 3]) / dt
        yaw_rate = _wrap(np.diff(ego[:, 2])) / dt
    return _mean_abs(np.diff(accel) / dt), _mean_abs(np.diff(yaw_rate) / dt)


def merge_gaps(ego: np.ndarray, agents: np.ndarray, agent_mask: np.ndarray, target_lane_y: float,
               lane_width: float, vehicle_length: float) -> tuple[float, float, int, int]:
    """At one step: ego (4,), agents (N, 4) -> (gap_ahead, gap_behind, index ahead,
    index behind) among real agents whose centre is inside the target lane."""
    agents = np.asarray(agents, float).reshape(-1, 4)
    mask = np.asarray(agent_mask, bool).reshape(-1)
    in_lane = mask & (np.abs(agents[:, 1] - target_lane_y) <= 0.5 * lane_width) & np.isfinite(agents).all(1)
    dx = agents[:, 0] - ego[0]
    gap_a = gap_b = math.nan
    ia = ib = -1
    ahead = np.where(in_lane & (dx >= 0))[0]
    behind = np.where(in_lane & (dx < 0))[0]
    if ahead.size:
        ia = int(ahead[np.argmin(dx[ahead])])
        gap_a = float(dx[ia] - vehicle_length)
    if behind.size:
        ib = int(behind[np.argmax(dx[behind])])
        gap_b = float(-dx[ib] - vehicle_length)
    return gap_a, gap_b, ia, ib


def _velocity(x: torch.Tensor) -> torch.Tensor:
    """(P, 2) velocity vectors speed (cos heading, sin heading) of states (P, 4)."""
    return x[:, 3:4] * torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2])], -1)


def safety_metrics(ego: np.ndarray, agents: np.ndarray, agent_mask: np.ndarray, vehicle_length: float = 5.0,
                   vehicle_width: float = VEHICLE_WIDTH) -> tuple[float, float]:
    """(min_gap [m], min_ttc [s]) of the module docstring from ego (S+1, 4),
    agents (S+1, N, 4) and agent_mask (N,)."""
    ego = np.asarray(ego, float)
    agents = np.asarray(agents, float).reshape(ego.shape[0], -1, 4)
    mask = np.asarray(agent_mask, bool).reshape(-1)
    # only real, present pairs: a NaN pose would read as an overlap in the box test
    valid = mask[None, :] & np.isfinite(agents).all(-1) & np.isfinite(ego).all(-1)[:, None]
    s_idx, n_idx = np.nonzero(valid)
    if s_idx.size == 0:
        return math.nan, math.nan
    a = torch.as_tensor(agents[s_idx, n_idx], dtype=torch.float64)  # (P, 4) one row per (step, agent) pair
    e = torch.as_tensor(ego[s_idx], dtype=torch.float64)
    gap = box_distance(e[:, :2], e[:, 2], a[:, :2], a[:, 2], vehicle_length, vehicle_width)
    rel_p = a[:, :2] - e[:, :2]
    closing = -(rel_p * (_velocity(a) - _velocity(e))).sum(-1) / rel_p.norm(dim=-1).clamp_min(1e-9)
    ttc = torch.where(closing > MIN_CLOSING_SPEED, gap / closing, torch.full_like(gap, math.inf))
    ttc = torch.where(gap <= 0.0, torch.zeros_like(ttc), ttc)
    return float(gap.min()), float(ttc.min())


def episode_metrics(ego: np.ndarray, agents: np.ndarray, agent_mask: np.ndarray, in_target_lane: np.ndarray,
                    crashed: np.ndarray, dt: float, target_lane_y: float, lane_width: float = 4.0,
                    vehicle_length: float = 5.0, controls: Optional[np.ndarray] = None,
                    goal: str = "merge") -> dict[str, Any]:
    """The metrics of the module docstring as a dict of Python scalars.

    ``goal="cross"`` (intersection scenes): ``in_target_lane`` holds "has crossed"
    (left the intersection on its exit lane), success is crossing without a
    collision, ``time_to_cross`` its time; the gaps are NaN (no target lane).
    """
    ego = np.asarray(ego, float)
    agents = np.asarray(agents, float).reshape(ego.shape[0], -1, 4)
    agent_mask = np.asarray(agent_mask, bool).reshape(-1)
    in_lane = np.asarray(in_target_lane, bool)
    crashed = np.asarray(crashed, bool)
    collision = bool(crashed.any())
    merged = np.where(in_lane)[0]
    out: dict[str, Any] = {"collision": collision, "success": bool(merged.size > 0 and not collision)}
    out["time_to_cross"] = math.nan
    if merged.size and goal == "cross":
        k = int(merged[0])
        out.update(merge_step=k, time_to_merge=math.nan, time_to_cross=k * dt, gap_ahead=math.nan,
                   gap_behind=math.nan, merged_behind=-1, merged_ahead_of=-1)
    elif merged.size:
        k = int(merged[0])
        gap_a, gap_b, ia, ib = merge_gaps(ego[k], agents[k], agent_mask, target_lane_y, lane_width, vehicle_length)
        out.update(merge_step=k, time_to_merge=k * dt, gap_ahead=gap_a, gap_behind=gap_b,
                   merged_behind=ia, merged_ahead_of=ib)
    else:
        out.update(merge_step=-1, time_to_merge=math.nan, gap_ahead=math.nan, gap_behind=math.nan,
                   merged_behind=-1, merged_ahead_of=-1)
    out["mean_speed"] = float(ego[:, 3].mean())
    out["mean_jerk"], out["mean_angular_jerk"] = jerk_metrics(ego, dt, controls)
    d = np.linalg.norm(agents[:, agent_mask, :2] - ego[:, None, :2], axis=-1)
    if agent_mask.any() and np.isfinite(d).any():  # NaN: vehicles that have left the scene
        out["min_distance"] = float(np.nanmin(d))
    else:
        out["min_distance"] = math.nan
    out["min_gap"], out["min_ttc"] = safety_metrics(ego, agents, agent_mask, vehicle_length)
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


@dataclass
class EpisodeResult:
    """One closed-loop episode. Scalars as in :func:`episode_metrics`; arrays numpy.

    Fields beyond the metrics:
        scene, seed, planner, predictor: what ran.
        steps: control steps taken (S); duration [s] = S dt; terminated (crash),
            truncated (time ran out, or the runner's ``max_steps``).
        fallbacks: planner steps that fell back to the braking plan.
        min_gap: [m], min_ttc: [s] (see the module docstring; NaN in lines
            written before they existed).
        safety_interventions: control steps at which the planner's safety layer
            returned its braking fallback (no solved plan passed the final check;
            ``PlanDiagnostics.safety_intervened``); 0 for planners without one.
        constraint_violation: [m] largest chance-constraint violation of the chosen
            plans over the episode (cc_mpc; 0 for the other planners).
        planner_ms: mean wall time of the batched planner call per step [ms]
            (shared by all scenes of the batch); wall_s: the batch's wall time [s].
        agent_phi: (N, 3) the agents' true φ at the end; agent_defensive (N,).
        phi_mean: (S+1, N, 3) the belief's posterior mean per agent after the
            update at each step (step 0: the prior).
        phi2_ranking: agent indices sorted by the final posterior φ₂, highest first
            (real agents only).
        p_defensive: (S+1, N) the belief's P(defensive) per agent after each update,
            defensive: (S+1, N) the true types then (both empty in scenes without
            types); classified [%], brier, log_loss, time_to_classify [s],
            switch_delay [s]: the estimator's metrics (:mod:`.estimation`; NaN
            without types).
        candidate: (S,) index of the reference candidate the planner chose each step
            (see :mod:`torchprobe.runner.reference`).
        time_to_cross: [s] intersection scenes: time of the first step across (NaN
            if never, and in the lane-change scenes; merge_step is that step then).
        dt: [s] control step; target_lane_y / origin_lane_y [m]: centre lines of the
            target lane and of the lane the ego started in; lane_width [m].
        batch_id: which closed-loop batch ran it (episodes sharing one share ``timing``).
        timing: wall time [s] of that whole batch by stage: observe_s, belief_s,
            predict_s, plan_s (reference + planner), sim_s (env steps, rendering).
        trajectory: with ``record``: ego (S+1, 4), agents (S+1, N, 4), controls (S, 2)
            [a, ω] sent, in_target_lane (S+1,), crashed (S+1,), fell_back (S,),
            safety_intervened (S,), info (S, N) Info^i
            of the chosen plans, risk (S, N, K) each mode's peak risk along the chosen
            plan, probs (S, N, K), pred_means (S, N, K, T, 2), pred_covs (S, N, K, T, 2, 2)
            the predictions, plan (S, T+1, 4) the chosen plans, particles
            (S+1, N, M, D) and log_weights (S+1, N, M) the belief after each update,
            mode_names (K,) the predictor's names of its modes, and with ``render``
            frames (S+1, H, W, 3) uint8; else None.
    """

    scene: str
    seed: int
    planner: str
    predictor: str
    steps: int
    duration: float
    terminated: bool
    truncated: bool
    success: bool
    collision: bool
    time_to_merge: float
    merge_step: int
    gap_ahead: float
    gap_behind: float
    merged_ahead_of: int
    merged_behind: int
    mean_speed: float
    mean_jerk: float
    mean_angular_jerk: float
    min_distance: float
    fallbacks: int
    constraint_violation: float
    planner_ms: float
    wall_s: float
    agent_phi: np.ndarray
    agent_defensive: np.ndarray
    phi_mean: np.ndarray
    phi2_ranking: list
    candidate: np.ndarray
    time_to_cross: float = math.nan
    dt: float = 0.1
    target_lane_y: float = math.nan
    origin_lane_y: float = math.nan
    lane_width: float = math.nan
    min_gap: float = math.nan
    min_ttc: float = math.nan
    safety_interventions: int = 0
    p_defensive: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    defensive: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    classified: float = math.nan
    brier: float = math.nan
    log_loss: float = math.nan
    time_to_classify: float = math.nan
    switch_delay: float = math.nan
    batch_id: str = ""
    timing: dict = field(default_factory=dict)
    trajectory: Optional[dict] = field(default=None, repr=False)

    def to_dict(self, timing: bool = True, trajectory: bool = False) -> dict:
        """Plain JSON-able dict (arrays as lists, NaN as None). ``timing=False``
        leaves out planner_ms, wall_s, batch_id and timing (for comparing runs);
        the recorded trajectory only with ``trajectory=True`` (it can be large)."""
        saved, self.trajectory = self.trajectory, None  # asdict would deep-copy the arrays
        try:
            d = asdict(self)
        finally:
            self.trajectory = saved
        if trajectory:
            d["trajectory"] = saved
        else:
            d.pop("trajectory")
        if not timing:
            for k in ("planner_ms", "wall_s", "batch_id", "timing"):
                d.pop(k)
        return _jsonable(d)


#: EpisodeResult fields held as numpy arrays (lists in a results line).
_ARRAY_FIELDS = {"agent_phi": float, "agent_defensive": bool, "phi_mean": float, "candidate": int,
                 "p_defensive": float, "defensive": bool}


def result_from_dict(d: dict) -> EpisodeResult:
    """An :class:`EpisodeResult` from a results line (:meth:`EpisodeResult.to_dict`):
    arrays back to numpy, None back to NaN for float metrics (``min_ttc``: to inf
    where ``min_gap`` is finite, see the module docstring); unknown keys are
    ignored (lines written by newer versions), missing optional ones defaulted."""
    kw = {}
    for f in fields(EpisodeResult):
        if f.name not in d:
            continue
        v = d[f.name]
        if f.name in _ARRAY_FIELDS:
            tp = _ARRAY_FIELDS[f.name]
            v = np.array([] if v is None else v, dtype=tp)  # None -> NaN for floats
        elif v is None and f.type in ("float", float):
            v = math.nan
        kw[f.name] = v
    if d.get("min_ttc", 0.0) is None and math.isfinite(kw.get("min_gap", math.nan)):
        kw["min_ttc"] = math.inf  # an agent was there but never closing in
    return EpisodeResult(**kw)
