"""The safety layer's pieces (DESIGN.md, Safety layer): which modes are guarded,
the agents' bodies along their mode paths, the footprint and terminal margins
the solve keeps positive, and the exact check of a finished plan.

Margins are in metres, >= 0 where safe:

- footprint: the smallest distance between a circle of the ego's cover and one
  of the agent mode's, minus two radii (each body is covered by ``circles``
  circles along its heading; an agent whose heading is unknown, standing
  throughout, by one disc over its whole body);
- RSS (Shalev-Shwartz et al. 2017, longitudinal rule with ρ = 0), at the first
  and the last step of the horizon (``RSS_STEPS``): for each mode ahead of the
  ego, overlapping it sideways, the bumper gap along the ego's heading minus
  ``d_min = [v_e² / (2 b_min) + v_e dt - v_f² / (2 b_max)]⁺``, v_f the mode's
  speed along the ego's heading (>= 0), b_min the ego's braking bound (the
  v_e dt: the Euler steps of a stop cover more than the continuous v²/(2b)).

A mode behind the ego and heading its way (a follower) is guarded only for its
response time (``cfg.follower_response``): after it, RSS leaves the distance to
the rear car.

Shapes: B plans, N agents, K modes, T steps, C circles.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch

from ..chance import PATH_MIN_STEP, circle_offsets, path_headings
from ..config import SafetyConfig
from ..types import GaussianMixture
from .geometry import box_disc_distance, boxes_overlap

Tensor = torch.Tensor


def cover_radius(cfg: SafetyConfig) -> float:
    """[m] Radius of each of the ``circles`` circles covering a length x width box."""
    return math.hypot(0.5 * cfg.length / cfg.circles, 0.5 * cfg.width)


def body_radius(cfg: SafetyConfig) -> float:
    """[m] Radius of the one disc covering the whole box (agents of unknown heading)."""
    return math.hypot(0.5 * cfg.length, 0.5 * cfg.width)


def guarded_modes(probs: Tensor, mask: Tensor, floor: float) -> Tensor:
    """(B, N, K) bool: real agents' modes with probability >= ``floor``."""
    return mask[..., None] & (probs >= floor)


@dataclass(frozen=True)
class AgentBodies:
    """The agents' bodies along their mode paths (plan-independent: once per solve).

    Fields:
        heading: (B, N, K, T) [rad] path tangents (0 where unknown).
        known: (B, N, K, T) bool, the heading is known (the mode or a sibling moves).
        extra: (B, N, K, T) [m] what the cover's radius grows by where the heading
            is unknown (one disc over the whole body instead of C circles).
        velocity: (B, N, K, 2, 2) [m/s] each mode's velocity at the steps of
            ``RSS_STEPS``; at: (B, N, K, 2, 2) its positions there.
        middle, tangent: (2, B, N, K, T) the mode's position and unit heading (0 where
            unknown) as x and y planes (what the fused kernel screens and packs).
        offsets: (C,) [m] the cover circles' offsets along the heading.
    """

    heading: Tensor
    known: Tensor
    extra: Tensor
    velocity: Tensor
    at: Tensor
    middle: Tensor
    tangent: Tensor
    offsets: Tensor

    @cached_property
    def centres(self) -> Tensor:
        """(C, 2, B, N, K, T) cover circle centres, x and y a contiguous plane per circle
        (the torch margins' inner loop; the native kernels place the circles themselves)."""
        return (self.middle[None] + self.offsets[:, None, None, None, None, None] * self.tangent[None]).contiguous()

    def rows(self, idx: Tensor) -> "AgentBodies":
        """The bodies of plans ``idx`` (a (P,) index into B)."""
        return AgentBodies(self.heading[idx], self.known[idx], self.extra[idx], self.velocity[idx], self.at[idx],
                           self.middle[:, idx], self.tangent[:, idx], self.offsets)


#: Horizon steps (0-based into t = 1..T) where the RSS distance must hold: the first,
#: where the prediction is closest to the truth (so a leader that brakes harder than
#: predicted is answered at once), and the last (the plan stays recursively feasible).
RSS_STEPS = (0, -1)


def agent_bodies(means: Tensor, cfg: SafetyConfig, dt: float, native: bool = False) -> AgentBodies:
    """:class:`AgentBodies` of mode paths ``means (B, N, K, T, 2)``. ``native``: in one
    C++ call (:mod:`torchprobe.native`, loaded); this torch code is its reference."""
    off = circle_offsets(cfg.circles, cfg.length, means.dtype, means.device)
    extra_unknown = body_radius(cfg) - cover_radius(cfg)
    idx = [t for t in RSS_STEPS if t < means.shape[-2]]
    if native:
        tangent, middle, heading, known, extra, velocity, at = torch.ops.torchprobe.agent_bodies(
            means, PATH_MIN_STEP, extra_unknown, idx, float(dt))
        return AgentBodies(heading, known, extra, velocity, at, middle, tangent, off)
    tangent, known = path_headings(means, PATH_MIN_STEP)
    heading = torch.atan2(tangent[..., 1], tangent[..., 0])
    extra = torch.full_like(heading, extra_unknown).masked_fill(known, 0.0)  # in the paths' dtype
    # velocities at the steps the RSS margins are taken (RSS_STEPS), by differences
    if means.shape[-2] > 1:
        step = torch.cat([means[..., 1:2, :] - means[..., 0:1, :], means[..., 1:, :] - means[..., :-1, :]], -2)
        velocity = step[..., idx, :] / dt
    else:
        velocity = torch.zeros_like(means[..., idx, :])
    return AgentBodies(heading, known, extra, velocity, means[..., idx, :].contiguous(),
                       means.movedim(-1, 0).contiguous(), tangent.movedim(-1, 0).contiguous(), off)


#: cos of the largest heading difference at which a mode behind the ego counts as a follower
FOLLOWER_COS = 0.5


def first_free_step(cfg: SafetyConfig, dt: float, horizon: int) -> int:
    """The first step (0-based into t = 1..T) past a follower's response time
    (``horizon`` where there is none): the one rule of :func:`follower_entries`, the
    footprint term and the native check."""
    return next((t for t in range(horizon) if (t + 1) * dt > cfg.follower_response + 1e-9), horizon)


def follower_entries(ego_states: Tensor, bodies: AgentBodies, cfg: SafetyConfig, dt: float) -> Tensor:
    """(B, N, K, T) bool: entries past a follower's response time, where the mode is
    behind the ego and heading its way (``cfg.follower_response``): not guarded.
    ego_states (B, T, 4) at t = 1..T."""
    th = ego_states[..., 2][:, None, None]
    c, s = torch.cos(th), torch.sin(th)
    rx = bodies.middle[0] - ego_states[..., 0][:, None, None]
    ry = bodies.middle[1] - ego_states[..., 1][:, None, None]
    behind = (c * rx + s * ry) < 0
    same_way = (c * bodies.tangent[0] + s * bodies.tangent[1]) > FOLLOWER_COS
    T = ego_states.shape[1]
    late = torch.arange(T, device=ego_states.device) >= first_free_step(cfg, dt, T)
    return behind & same_way & late


def footprint_margins(ego_states: Tensor, bodies: AgentBodies, cfg: SafetyConfig) -> Tensor:
    """Cover-to-cover margins (B, N, K, T) [m] of ego states ``(B, T, 4)`` (t = 1..T)."""
    pos, th = ego_states[..., :2], ego_states[..., 2]
    off = bodies.offsets.to(pos.dtype)
    head = torch.stack([torch.cos(th), torch.sin(th)], -1)  # (B, T, 2)
    d2 = None
    for i in range(cfg.circles):
        e = (pos + off[i] * head)[:, None, None]  # (B, 1, 1, T, 2)
        for j in range(cfg.circles):
            dx, dy = e[..., 0] - bodies.centres[j, 0], e[..., 1] - bodies.centres[j, 1]
            dij = dx * dx + dy * dy
            d2 = dij if d2 is None else torch.minimum(d2, dij)
    # the closest pair binds; sqrt of the minimum, once
    return d2.clamp_min(1e-12).sqrt() - 2.0 * cover_radius(cfg) - bodies.extra


def rss_margins(ego: Tensor, means: Tensor, velocity: Tensor, cfg: SafetyConfig,
                brake: float, dt: float) -> tuple[Tensor, Tensor]:
    """RSS longitudinal margins of the ego against modes at the same steps.

    ego: (B, S, 4) plan states; means: (B, N, K, S, 2) the modes' positions and
    velocity (B, N, K, S, 2) their velocities at those steps; brake: b_min [m/s²],
    the ego's braking bound; dt [s] the step of the ego's Euler dynamics, whose
    braking to a stop covers at most v²/(2b) + v dt (the sum of v dt over the steps,
    the last one cut short by the stop), not the continuous v²/(2b). Returns margin (B, N, K, S) [m] and ahead (B, N, K, S)
    bool (the mode is ahead of the ego and overlaps it sideways: where the
    margin applies).
    """
    th = ego[..., 2][:, None, None]
    c, s = torch.cos(th), torch.sin(th)
    d = means - ego[:, None, None, :, :2]
    lon = c * d[..., 0] + s * d[..., 1]
    lat = -s * d[..., 0] + c * d[..., 1]
    with torch.no_grad():
        ahead = (lon > 0) & (lat.abs() < cfg.width + cfg.lateral_margin)
    v_e = ego[..., 3].clamp_min(0.0)[:, None, None]
    v_f = (c * velocity[..., 0] + s * velocity[..., 1]).clamp_min(0.0)
    d_min = torch.relu(v_e * v_e / (2.0 * brake) + dt * v_e - v_f * v_f / (2.0 * cfg.leader_brake))
    return lon - cfg.length - d_min, ahead


def barrier(g: Tensor, clearance: float) -> Tensor:
    """Elementwise cost of margins g [m]: 0 for g >= clearance, (clearance / g - 1)²
    below, growing without bound as g -> 0; under a tenth of the clearance it
    continues as the quadratic with the same value, slope and curvature, so that
    an infeasible iterate still has a finite cost and a gradient out."""
    c0 = clearance
    g0 = 0.1 * c0
    gg = g.clamp(g0, c0)
    inner = (c0 / gg - 1.0) ** 2
    # value, slope and curvature of (c0/g - 1)² at g0, for the extension below it
    f0 = (c0 / g0 - 1.0) ** 2
    f1 = -2.0 * (c0 / g0 - 1.0) * c0 / g0**2
    f2 = 2.0 * c0**2 / g0**4 + 4.0 * (c0 / g0 - 1.0) * c0 / g0**3
    below = g0 - g
    ext = f0 - f1 * below + 0.5 * f2 * below * below
    return torch.where(g < g0, ext, torch.where(g < c0, inner, torch.zeros_like(g)))


@dataclass
class SafetyCheck:
    """The final check of B plans.

    Fields:
        ok: (B,) bool, the plan passes both parts.
        footprint_ok: (B,) no overlap of the exact bodies with a guarded mode.
        terminal_ok: (B,) the RSS terminal condition holds (True when off).
        min_margin: (B,) [m] the smallest cover-to-cover margin to a guarded mode along
            the plan (a lower bound of the body distance; the disc's distance for an agent
            of unknown heading; inf where none; 0 where the bodies overlap).
        first_hit: (B,) the first step (1..T) at which the bodies overlap, T + 1 where they
            never do; None from the native check, which does not compute it.
    """

    ok: Tensor
    footprint_ok: Tensor
    terminal_ok: Tensor
    min_margin: Tensor
    first_hit: Tensor | None = None


def check_plans(states: Tensor, prediction: GaussianMixture, cfg: SafetyConfig, brake: float, dt: float,
                bodies: AgentBodies | None = None, native: bool = False) -> SafetyCheck:
    """Check plans ``states (B, T+1, 4)`` against every guarded mode of
    ``prediction`` (B, N, K, T, ·): the exact oriented boxes (grown by
    ``cfg.check_margin``) at every step t = 1..T must not overlap, an agent of
    unknown heading being its covering disc (a follower past its response time
    excepted, :func:`follower_entries`); and the terminal condition.
    ``bodies``: the modes' (:func:`agent_bodies`), where already computed.
    ``native``: in one C++ call (:mod:`torchprobe.native`, loaded); this torch code is
    its reference."""
    if bodies is None:
        bodies = agent_bodies(prediction.means, cfg, dt, native)
    guarded = guarded_modes(prediction.probs, prediction.mask, cfg.prob_floor)
    return check_bodies(states, bodies, guarded, cfg, brake, dt, native)


def check_bodies(states: Tensor, bodies: AgentBodies, guarded: Tensor, cfg: SafetyConfig, brake: float, dt: float,
                 native: bool = False, per: int = 1) -> SafetyCheck:
    """:func:`check_plans` of plans ``states (B·per, T+1, 4)`` against the modes'
    ``bodies`` (B, N, K, T), of which ``guarded`` (B, N, K) bool are guarded
    (:func:`guarded_modes`); ``per`` consecutive plans to a scene."""
    with torch.no_grad():
        if native:
            return _check_native(states, guarded, cfg, brake, dt, bodies, per)
        if per != 1:
            scene_of = torch.arange(states.shape[0], device=states.device) // per
            bodies, guarded = bodies.rows(scene_of), guarded[scene_of]
        means = bodies.middle.movedim(0, -1)  # (B, N, K, T, 2)
        ego = states[:, 1:]  # (B, T, 4)
        guarded = guarded[..., None]  # (B, N, K, 1)
        e_pos, e_th = ego[:, None, None, :, :2], ego[:, None, None, :, 2]
        m = cfg.check_margin
        box_hit = boxes_overlap(e_pos, e_th, means, bodies.heading, cfg.length, cfg.width, m)
        disc = box_disc_distance(e_pos, e_th, means, body_radius(cfg), cfg.length + 2 * m,
                                 cfg.width + 2 * m)
        hit = torch.where(bodies.known, box_hit, disc <= 0) & ~follower_entries(ego, bodies, cfg, dt)
        hit_t = (hit & guarded).flatten(1, 2).any(1)  # (B, T)
        footprint_ok = ~hit_t.any(1)
        T = hit_t.shape[1]
        steps = torch.arange(1, T + 1, device=hit_t.device)
        first_hit = torch.where(hit_t, steps, torch.full_like(steps, T + 1)).amin(1) if T else \
            torch.ones(states.shape[0], dtype=torch.long, device=states.device)
        # distance where it is cheap to have: the disc's for unknown headings, the cover's otherwise
        gap = torch.where(bodies.known, footprint_margins(ego, bodies, cfg).clamp_min(0.0), disc.clamp_min(0.0))
        gap = torch.where(hit, torch.zeros_like(gap), gap)
        gap = torch.where(guarded, gap, torch.full_like(gap, math.inf))
        min_margin = gap.flatten(1).amin(1) if gap[0].numel() else states.new_full((states.shape[0],), math.inf)
        if cfg.terminal and means.shape[1] > 0:
            g_t, ahead = rss_margins(ego[:, list(RSS_STEPS)], bodies.at, bodies.velocity, cfg, brake, dt)
            terminal_ok = ~((g_t < 0) & ahead & guarded).flatten(1).any(1)
        else:
            terminal_ok = torch.ones_like(footprint_ok)
        return SafetyCheck(ok=footprint_ok & terminal_ok, footprint_ok=footprint_ok, terminal_ok=terminal_ok,
                           min_margin=min_margin, first_hit=first_hit)


def _check_native(states: Tensor, guarded: Tensor, cfg: SafetyConfig, brake: float, dt: float,
                  bodies: AgentBodies, per: int = 1) -> SafetyCheck:
    ego = states[:, 1:]
    T = ego.shape[1]
    steps = list(RSS_STEPS) if cfg.terminal and bodies.heading.shape[1] > 0 else []
    consts = [cfg.length, cfg.width, cfg.check_margin, body_radius(cfg), 2.0 * cover_radius(cfg),
              cfg.width + cfg.lateral_margin, float(brake), cfg.leader_brake, float(dt), FOLLOWER_COS]
    footprint_ok, terminal_ok, margin = torch.ops.torchprobe.check_plans(
        ego, bodies.middle, bodies.tangent, bodies.heading, bodies.known, bodies.extra, guarded, bodies.at,
        bodies.velocity, bodies.offsets.to(ego.dtype), steps, consts, first_free_step(cfg, dt, T), per)
    return SafetyCheck(ok=footprint_ok & terminal_ok, footprint_ok=footprint_ok, terminal_ok=terminal_ok,
                       min_margin=margin)
