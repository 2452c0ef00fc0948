"""The lane-change drivers' reward model, shared by the drivers and the ego's belief.

The simulated drivers (:class:`torchprobe.envs.reward_driver.RewardDriver`) act on
it, and the belief's ``observation: driver`` scores their choices with it
(:mod:`torchprobe.runner.driver_likelihood`): one definition, one set of defaults
(:class:`torchprobe.config.DriverConfig`).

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

import numpy as np

from .config import PHI_AGGRESSIVE, PHI_AGGRESSIVE_MC, PHI_DEFENSIVE, DriverConfig

__all__ = ["PHI_AGGRESSIVE", "PHI_AGGRESSIVE_MC", "PHI_DEFENSIVE", "DriverConfig", "candidate_motion",
           "driver_features", "choose_acceleration"]


def candidate_motion(s0: np.ndarray, v0: np.ndarray, acc: np.ndarray, tau: np.ndarray, v_max: float):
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
                    v_bar: np.ndarray, paths: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reward features of every candidate, and which candidates are safe.

    Everything is in each agent's own lane frame (s along the lane, l lateral).

    Args:
        state: (N, 3) the agents' [s, l, v] (v the speed along the lane) [m, m, m/s].
        others: (N, J, 4) every other vehicle's [s, l, v_s, v_l] in that agent's frame.
        others_mask: (N, J) bool, real entries of ``others``.
        cfg: driver settings.
        v_bar: (N,) desired speeds [m/s].
        paths: (N, J, T, 2) [s, l] of the others at τ = dt .. T dt; None: their
            current velocity held (what the drivers assume). The planner's mode
            probabilities pass the ego's candidate plans here.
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
    s, v = candidate_motion(s0, v0, acc, tau, cfg.max_speed)  # (N, A, T)

    speed = -np.abs(v - np.asarray(v_bar, dtype=float)[:, None, None]).sum(-1)
    # x̄: the lane centre from here at v̄ (at the current speed instead, the lane
    # term would outweigh the speed term over 3 s and a driver that had yielded
    # would never speed up again: for φ1 = φ3 the two balance exactly)
    s_ref = s0[:, None, None] + np.asarray(v_bar, dtype=float)[:, None, None] * tau
    lane = -np.sqrt((s - s_ref) ** 2 + (l0 ** 2)[:, None, None]).sum(-1)

    dl0 = others[..., 1] - l0[:, None]  # (N, J)
    if paths is None:  # others at constant velocity: (N, J, T)
        os_ = others[..., 0:1] + others[..., 2:3] * tau
        dl = dl0[..., None] + others[..., 3:4] * tau
    else:
        paths = np.asarray(paths, dtype=float)
        os_, dl = paths[..., 0], paths[..., 1] - l0[:, None, None]
    side = np.where(dl0 >= 0, 1.0, -1.0)[..., None]
    # lateral motion stops at the agent's centre line: |Δl| shrinks to 0, never flips side
    dl = np.maximum(side * dl, 0.0)  # (N, J, T)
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
