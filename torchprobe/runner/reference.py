"""The ego's reference trajectory from the route, and candidate references per gap.

The route of the lane-change scenes is "drive in the target lane": the plain
reference runs along the target lane's centre (y = ``lane_y``) at a desired
speed, easing laterally from the ego's current position (smoothstep over
``lateral_time``), heading along the path (:func:`lane_reference`).

Which gap to merge into is a local optimum the gradient solver will not cross
by itself (DESIGN.md item 11), so :func:`gap_references` also builds one
candidate reference per gap in the target lane, solved side by side by the
planner (``reference (B, C, T+1, 4)``), which keeps the best:

    candidate 0      behind the last (trailing) vehicle: slot ``slot_spacing`` behind it
    candidate j      between the j-th and (j+1)-th vehicle from the back: their midpoint
    candidate n      ahead of the leading vehicle: slot ``slot_spacing`` ahead of it
                     (only with ``ahead_of_leader``; else a copy of candidate 0)

(n real vehicles in the target lane, sorted by x; C = N + 1 for N agent slots,
candidates beyond n + 1 are copies of candidate 0, so that padding changes
nothing; the runner prices them out of the choice, :func:`unused_candidate_costs`,
rather than leave an exact tie to rounding).

Each slot moves with its vehicles at constant velocity. A candidate's x
pursues its slot from the ego's x: speed along x = the slot's speed plus
(slot - x) / ``approach_time``, the correction held within ±``approach_speed``
and the speed within [0, ``max_speed``] (a slot far behind is approached by
slowing down, never by reversing). A pursuit, not an ease over a fixed time:
the reference is rebuilt from the ego's state every step, and a pursuit asks
for the same speed correction from wherever it starts, where a smoothstep
would always start flat and ask for almost nothing in the first steps. The
speed reference is that speed along x (as in the plain reference).

Laterally, a candidate aims at the target lane only where it is aligned with
its slot: the lateral goal blends from ``origin_y`` (the lane the ego comes
from) at a misalignment of ``align_distance`` or more to ``lane_y`` at none, so
a candidate whose gap is far ahead or behind first drives there in its own
lane. y eases from the ego's y onto that goal over the distance the plain
reference covers in ``lateral_time`` (the aligned plain-speed candidate is
exactly the plain reference; one that slows down stretches its lane change).

Probing (the first ``commit_time`` of an episode, rows flagged ``probing``):
every candidate noses in where the ego is, ``probe_lateral`` of the way to the
target lane (0.5: the body's centre on the lane line), and moves with its
slot's speed without pursuing it. So the ego first shows itself to the driver
beside it and sees whether that one yields, before any candidate drops back
to a gap behind or drives on to one ahead. Why (measured, scenes A.1-A.3 with
the ego beside the front gap): pursuing from the first step, the candidates
for the gaps behind asked for 3 m/s at once and the ego braked from 6 to
2.5 m/s within 1 s, before the defensive driver beside it had reacted; with a
whole lane change during a 4 s probe (and no price on progress), the ego sat
in the gap in front of an aggressive driver by the end of the probe and was
hit when it gave up.

Shapes: B scenes, N agent slots, T horizon steps, C candidates.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import torch

from ..config import CheckedConfig, ConfigError

Tensor = torch.Tensor

#: Selection cost the runner adds to the copies of candidate 0 that stand in for
#: missing gaps (finite: the planner rejects non-finite candidate costs).
UNUSED_CANDIDATE_COST = 1e6


@dataclass(frozen=True)
class ReferenceConfig(CheckedConfig):
    """How the runner builds the ego's reference."""

    desired_speed: Optional[float] = None  # [m/s] plain reference speed; None: the scene's v̄
    lateral_time: float = 2.5  # [s] y eases onto the target lane centre over this (smoothstep)
    candidates: Literal["gaps", "lane"] = "gaps"  # gaps: one reference per gap (C = N + 1); lane: plain only
    approach_time: float = 2.0  # [s] time constant of a candidate's pursuit of its slot
    approach_speed: float = 3.0  # [m/s] largest speed correction of that pursuit (relative to the slot)
    align_distance: float = 7.0  # [m] misalignment with its slot from which a candidate keeps to its own lane
    # [s] probing period from the start of an episode (module docstring): without it
    # the ego never noses into a gap that another candidate could reach in its own
    # lane. 2.5 s (seed 0, probing planner, the five scenes): at 2.0 the ego gave
    # up on A.2's yielding driver before its yield showed (merged behind the last
    # vehicle); at 3.0 the same merges as at 2.5, but B.2's at 7.2 s, after the
    # switch of its driver at 7 s (6.9 s at 2.5)
    commit_time: float = 2.5
    # [-] how far towards the target lane every candidate noses in while probing:
    # 0 stays in the own lane, 0.5 puts the body's centre on the lane line, 1 is a
    # whole lane change. 0.6 (seed 0, probing, the five scenes): at 1 the same
    # merges, but A.1's ego came within 2.8 m of a driver, centre to centre (closer
    # than alongside in the next lane; 3.1 m at 0.6); at 0.5 B.2 merged at 7.1 s,
    # after its switch (6.9 s at 0.6); at 0.4 A.2's middle driver yielded too
    # little to be read and the ego merged behind the last vehicle
    probe_lateral: float = 0.6
    # lateral goal of a misaligned candidate: the lane the ego came from, or where it is now
    hold: Literal["origin", "current"] = "origin"
    # offer the slot ahead of the leading vehicle (candidate n). Off by default: it
    # lies 30 m or more ahead of an ego that starts among the vehicles, far beyond
    # the horizon, and the information gained while driving past everyone made the
    # probing planner chase it until time ran out (measured: all 18 of its 200
    # failures in the Monte Carlo lane change, at 7.5-8.3 m/s; no episode of any
    # planner merged there). Off, that candidate repeats candidate 0.
    ahead_of_leader: bool = False
    slot_spacing: float = 10.0  # [m] centre distance of the slots behind the last / ahead of the first vehicle
    max_speed: float = 15.0  # [m/s] candidate reference speeds are clipped to [0, max_speed]
    lane_tolerance: float = 2.0  # [m] a vehicle counts as in the target lane within this of its centre
    # Ranking the candidates (added to each candidate's objective when the planner
    # picks one, see candidate_costs): each candidate's reference tracks itself
    # equally well, so without a price on the progress a gap gives up, a gap far
    # behind (slow down, nobody behind it) always looks safest; and without a price
    # on switching, the choice flips with every small change of the costs.
    # [cost / m] per metre the candidate ends behind the plain reference. 5 (seed 0,
    # the five scenes): at 0, 2 and 3, A.1 and A.2 merged behind the last vehicle;
    # A.2's ego, beside a driver that had yielded 1.3 m/s and a gap opened to 4-5 m
    # bumper to bumper, still dropped back (its own-lane candidate tracks its own
    # reference as well and is safer)
    progress_weight: float = 5.0
    # [cost] for choosing another candidate than at the last committed step, from
    # commit_time on (while probing the candidates coincide, so that choice is no
    # commitment: the first step after it is free too). 50: in the
    # Monte Carlo lane change the probing ego flip-flopped between the gap ahead and
    # the one behind until time ran out (seed 82: 4 s towards one, then braking for
    # the other); at 50, 8 of its 10 such failures merge, and 40 other seeds are
    # unchanged (measured with a probing period of 4 s). Priced from
    # the start instead, it locked in the first step's choice (A.1 dropped behind
    # the defensive driver). 15 since the ego starts beside the front gap: at 50,
    # A.1's ego, once it had given up on the middle driver and was falling back
    # behind the last one, kept to that when the trailing driver yielded (merged
    # behind it at 18.9 s); at 15 and at 0 it took that gap (12.4 s; both measured
    # with probe_lateral 0.5)
    switch_cost: float = 15.0
    # intersection scenes: one candidate per target speed, as fractions of the route speed
    # (go through / slow down / stop: cross before or after the others, see runner/route.py)
    route_speeds: tuple[float, ...] = (1.0, 0.5, 0.0)
    route_accel: float = 2.0  # [m/s²] largest speed change per second of a route candidate's speed profile
    # [-] a route with a stop line (the intersection's box): candidates below this
    # fraction of the route speed stop at the line, and once the ego can no longer
    # stop there no candidate's target is below it, so none stands in the box
    # (runner/route.py)
    box_fraction: float = 0.75

    def check(self, path: str) -> None:
        for name in ("progress_weight", "switch_cost"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{path}.{name}: expected a value >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.probe_lateral <= 1.0:
            raise ConfigError(f"{path}.probe_lateral: expected a fraction in [0, 1], got {self.probe_lateral}")
        for name in ("lateral_time", "approach_time", "approach_speed", "align_distance", "slot_spacing",
                     "max_speed", "lane_tolerance", "route_accel"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")
        if self.desired_speed is not None and not self.desired_speed >= 0:
            raise ConfigError(f"{path}.desired_speed: expected a value >= 0, got {self.desired_speed}")
        if not self.commit_time >= 0:
            raise ConfigError(f"{path}.commit_time: expected a value >= 0, got {self.commit_time}")
        if not self.route_speeds or any(not 0 <= f <= 2 for f in self.route_speeds):
            raise ConfigError(f"{path}.route_speeds: expected fractions in [0, 2], got {self.route_speeds}")
        if not 0.0 < self.box_fraction <= 2.0:
            raise ConfigError(f"{path}.box_fraction: expected a fraction in (0, 2], got {self.box_fraction}")
        if self.hold not in ("origin", "current"):
            raise ConfigError(f"{path}.hold: expected 'origin' or 'current', got {self.hold!r}")
        if self.candidates not in ("gaps", "lane"):
            raise ConfigError(f"{path}.candidates: expected 'gaps' or 'lane', got {self.candidates!r}")


def _smoothstep(t: Tensor, duration: float) -> Tensor:
    s = (t / max(duration, 1e-9)).clamp(0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _assemble(x: Tensor, y: Tensor, dt: float) -> Tensor:
    """States (..., T+1, 4) from positions (..., T+1): heading along the path, speed
    of the path (forward differences, the last repeated)."""
    dx, dy = x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1]
    th = torch.atan2(dy, dx.clamp_min(1e-9))
    th = torch.cat([th, th[..., -1:]], dim=-1)
    v = torch.sqrt(dx * dx + dy * dy) / dt
    v = torch.cat([v, v[..., -1:]], dim=-1)
    return torch.stack([x, y, th, v], dim=-1)


def lane_reference(state0: Tensor, horizon: int, dt: float, speed: Tensor | float, lane_y: Tensor | float,
                   lateral_time: float = 2.5) -> Tensor:
    """Plain reference (B, T+1, 4): x at ``speed`` from the ego's x, y easing from the
    ego's y to ``lane_y`` over ``lateral_time`` [s], heading along the path, speed
    ``speed`` (the reference's own, not the path's, so that the lateral ease does
    not ask for extra speed).

    Args:
        state0: (B, 4) ego [x, y, heading, speed]; speed, lane_y: float or (B,).
    """
    B = state0.shape[0]
    kw = dict(dtype=state0.dtype, device=state0.device)
    t = torch.arange(horizon + 1, **kw) * dt
    speed = torch.as_tensor(speed, **kw).expand(B)
    lane_y = torch.as_tensor(lane_y, **kw).expand(B)
    x = state0[:, :1] + speed[:, None] * t
    y = state0[:, 1:2] + (lane_y - state0[:, 1])[:, None] * _smoothstep(t, lateral_time)
    ref = _assemble(x, y, dt)
    return torch.cat([ref[..., :3], speed[:, None, None].expand(B, horizon + 1, 1)], dim=-1)


def gap_slots(agents: Tensor, agent_mask: Tensor, lane_y: Tensor | float, horizon: int, dt: float,
              cfg: ReferenceConfig) -> tuple[Tensor, Tensor]:
    """Slot x positions per gap of the target lane, at t = 0..T.

    Args:
        agents: (B, N, 4) agent states [x, y, heading, speed] now.
        agent_mask: (B, N) bool real agents.
        lane_y: target lane centre y, float or (B,).
    Returns:
        slots (B, C = N + 1, T+1) [m] (arbitrary where invalid), valid (B, C) bool.
        Candidate c is described in the module docstring.
    """
    B, N, _ = agents.shape
    kw = dict(dtype=agents.dtype, device=agents.device)
    lane_y = torch.as_tensor(lane_y, **kw).expand(B)
    t = torch.arange(horizon + 1, **kw) * dt
    in_lane = agent_mask & ((agents[..., 1] - lane_y[:, None]).abs() <= cfg.lane_tolerance)
    in_lane = in_lane & torch.isfinite(agents).all(-1)
    x0 = torch.where(in_lane, agents[..., 0], torch.full_like(agents[..., 0], float("inf")))
    order = torch.argsort(x0, dim=1, stable=True)  # real in-lane agents first, back to front
    s = torch.gather(torch.where(in_lane[..., None], agents, torch.zeros_like(agents)), 1,
                     order[..., None].expand(B, N, 4))
    n = in_lane.sum(1)  # (B,)
    vx = s[..., 3] * torch.cos(s[..., 2])
    xt = s[..., 0:1] + vx[..., None] * t  # (B, N, T+1) sorted, constant velocity
    C = N + 1
    slots = torch.zeros(B, C, horizon + 1, **kw)
    valid = torch.zeros(B, C, dtype=torch.bool, device=agents.device)
    if N == 0:
        return slots, valid
    slots[:, 0] = xt[:, 0] - cfg.slot_spacing
    valid[:, 0] = n > 0
    if N > 1:
        slots[:, 1:N] = 0.5 * (xt[:, :-1] + xt[:, 1:])
    # ahead of the leader: the leader is sorted index n - 1
    lead = torch.gather(xt, 1, (n - 1).clamp_min(0)[:, None, None].expand(B, 1, horizon + 1))[:, 0]
    ahead = lead + cfg.slot_spacing
    j = torch.arange(C, device=agents.device)
    is_between = (j[None] >= 1) & (j[None] < n[:, None])
    is_ahead = j[None] == n[:, None]
    slots = torch.where(is_ahead[..., None] & (n[:, None, None] > 0), ahead[:, None], slots)
    valid = valid | (is_between & (n[:, None] > 1)) | (is_ahead & (n[:, None] > 0) & cfg.ahead_of_leader)
    return slots, valid


def gap_references(state0: Tensor, agents: Tensor, agent_mask: Tensor, horizon: int, dt: float,
                   lane_y: Tensor | float, cfg: ReferenceConfig, speed: Tensor | float,
                   origin_y: Tensor | float | None = None,
                   probing: Tensor | bool = False) -> tuple[Tensor, Tensor]:
    """Candidate references (B, C, T+1, 4), one per gap (see the module docstring),
    and valid (B, C). Invalid candidates (fewer vehicles than slots) repeat
    candidate 0 (with no vehicle at all: the plain :func:`lane_reference` at
    ``speed``), so they change nothing (a duplicate row ties with the original).

    Args:
        state0: (B, 4) ego; agents (B, N, 4), agent_mask (B, N).
        lane_y: target lane centre; origin_y: centre of the lane the ego comes from
            (float or (B,)); None: the ego's current y (a misaligned candidate then
            holds the ego where it is laterally).
        speed: the plain reference's speed (sets the lane-change distance).
        probing: bool or (B,) bool, rows in the probing period (module docstring).
    """
    B = state0.shape[0]
    kw = dict(dtype=state0.dtype, device=state0.device)
    plain = lane_reference(state0, horizon, dt, speed, lane_y, cfg.lateral_time)
    slots, valid = gap_slots(agents.to(**kw), agent_mask, lane_y, horizon, dt, cfg)
    C = slots.shape[1]
    x0 = state0[:, None, 0].expand(B, C)
    probe = torch.as_tensor(probing, device=state0.device).expand(B)[:, None]  # (B, 1)
    # pursuit of the slot, forwards only (see the module docstring); none while probing
    xs, vs = [x0], []
    for k in range(horizon):
        v_slot = (slots[..., k + 1] - slots[..., k]) / dt
        corr = ((slots[..., k] - xs[-1]) / cfg.approach_time).clamp(-cfg.approach_speed, cfg.approach_speed)
        corr = torch.where(probe, torch.zeros_like(corr), corr)
        v = (v_slot + corr).clamp(0.0, cfg.max_speed)
        vs.append(v)
        xs.append(xs[-1] + v * dt)
    x = torch.stack(xs, dim=-1)  # (B, C, T+1)
    v = torch.stack(vs + vs[-1:], dim=-1)
    lane_y = torch.as_tensor(lane_y, **kw).expand(B)[:, None, None]
    y0 = state0[:, None, None, 1]
    origin = y0 if origin_y is None else torch.as_tensor(origin_y, **kw).expand(B)[:, None, None]
    aligned = (1.0 - (slots - x).abs() / cfg.align_distance).clamp(0.0, 1.0)
    aligned = torch.where(probe[..., None], torch.full_like(aligned, cfg.probe_lateral), aligned)
    goal = origin + (lane_y - origin) * aligned
    dist = (torch.as_tensor(speed, **kw).expand(B) * cfg.lateral_time).clamp_min(1.0)[:, None, None]
    s = ((x - x0[..., None]) / dist).clamp(0.0, 1.0)
    y = y0 + (goal - y0) * (s * s * (3.0 - 2.0 * s))
    ref = _assemble(x, y, dt)
    ref = torch.cat([ref[..., :3], v[..., None]], dim=-1)  # speed reference: the speed along x
    # candidates beyond the real gaps repeat candidate 0 (priced out of the choice by
    # the runner, :func:`unused_candidate_costs`); with no vehicle at all, the plain one
    filler = torch.where(valid[:, :1, None, None], ref[:, :1], plain[:, None])
    ref = torch.where(valid[..., None, None], ref, filler)
    return ref, valid


def build_reference(state0: Tensor, agents: Tensor, agent_mask: Tensor, horizon: int, dt: float,
                    lane_y: Tensor | float, speed: Tensor | float, cfg: ReferenceConfig,
                    origin_y: Tensor | float | None = None,
                    probing: Tensor | bool = False) -> tuple[Tensor, Optional[Tensor]]:
    """The reference the runner hands to the planner and which of its candidates are
    real gaps: (B, T+1, 4) and None with ``candidates: lane`` (or no agent slots at
    all: the plain reference), else (B, N + 1, T+1, 4) gap candidates and valid (B, C)
    (:func:`gap_references`)."""
    if cfg.candidates == "lane" or agents.shape[1] == 0:
        return lane_reference(state0, horizon, dt, speed, lane_y, cfg.lateral_time), None
    return gap_references(state0, agents, agent_mask, horizon, dt, lane_y, cfg, speed, origin_y, probing)


def candidate_costs(reference: Tensor, plain_distance: Tensor, previous: Optional[Tensor],
                    cfg: ReferenceConfig, switching: Optional[Tensor] = None) -> Tensor:
    """Selection cost per candidate (B, C): ``progress_weight`` per metre that the
    candidate's reference falls short, over the horizon, of ``plain_distance (B,)``
    (what the plain reference at the desired speed covers), plus ``switch_cost``
    for every candidate other than ``previous (B,)`` (the index chosen at the
    last committed step; None or -1: none, nothing is priced).

    Args:
        reference: (B, C, T+1, 4) candidates (each starts at the ego).
    """
    steps = reference[:, :, 1:, :2] - reference[:, :, :-1, :2]
    covered = steps.norm(dim=-1).sum(-1)  # path length of each candidate (B, C): its progress
    lost = (plain_distance[:, None] - covered).clamp_min(0.0)
    cost = cfg.progress_weight * lost
    if previous is not None and cfg.switch_cost > 0:
        C = reference.shape[1]
        prev = previous.to(reference.device)[:, None]
        other = (torch.arange(C, device=reference.device)[None] != prev) & (prev >= 0)
        if switching is not None:  # (B,) bool: rows where switching is priced
            other = other & switching.to(reference.device)[:, None]
        cost = cost + cfg.switch_cost * other.to(cost.dtype)
    return cost


def unused_candidate_costs(valid: Tensor) -> Tensor:
    """``UNUSED_CANDIDATE_COST`` (B, C) for the copies of candidate 0 that stand in for
    missing gaps (``valid (B, C)`` False, from :func:`gap_references`), 0 for the real
    candidates and for candidate 0 itself (which with nobody at all is the plain
    reference). The runner adds it to the selection cost.

    Why: an exact tie between a copy and candidate 0 is broken by float rounding,
    and rounding differs with the batch: measured, A.1 alone chose a copy at one
    step and in a batch not (the episodes then 1e-9 m apart, and the recorded
    candidate index differed).
    """
    real = valid.clone()
    real[:, 0] = True
    return torch.where(real, 0.0, UNUSED_CANDIDATE_COST)
