"""The ego's reference along a route polyline (the intersection scenes).

Where the lane change has one candidate reference per gap
(:mod:`.reference`), a crossing has one per *speed*: going through at the
desired speed, or slowing to let crossing traffic pass first. As with the
gaps, that is a choice between local optima the gradient solver will not
cross by itself (DESIGN.md item 11), so the candidates are solved side by
side and the planner keeps the best.

Candidate c runs along the route from the ego's projection onto it, its speed
moving from the ego's current speed towards ``speed · fractions[c]`` at no
more than ``accel`` [m/s²]; positions on the polyline at that arc length,
heading its tangent, lateral offset easing from the ego's current offset to 0
over ``lateral_time`` (smoothstep).

A route with a stop line (the edge of the intersection's box, ``stop``: the arc
length where the ego's centre stands with its front bumper on the line) gets
a go / no-go rule, so that no candidate asks the ego to stand where crossing
traffic drives (measured: the collisions of the intersection Monte Carlo
were an ego that had stopped inside the box, hit in the side):

* while the ego can still stop before the line braking at ``brake``, a
  candidate whose target is below ``box_fraction`` of the route speed (it would
  stand) is held to the line: its speed at most ``sqrt(2 b d)`` with d the
  distance left to the stop point, b the larger of ``accel`` and what stopping
  there needs now (the "stop" candidate stops at the line, not wherever
  ``accel`` runs out; "slow" enters the box);
* once it cannot (past the point of no return, or inside the box), every
  candidate's target is at least ``box_fraction`` of the route speed: "stop"
  becomes "clear the box slowly". The planner's safety layer still brakes for
  a body in the way; what goes is only the reference that stood in the box.

Shapes: B scenes, P route points, T horizon steps, C = len(fractions).
"""
from __future__ import annotations

import math

import torch

from ..predictors.lanes import interpolate_polyline, project_to_polyline, segments

Tensor = torch.Tensor


def route_reference(state0: Tensor, route: Tensor, horizon: int, dt: float, speed: Tensor | float,
                    fractions: tuple[float, ...] = (1.0, 0.5, 0.0), accel: float = 2.0,
                    lateral_time: float = 2.0, stop: Tensor | None = None, brake: float = 5.0,
                    box_fraction: float = 0.75) -> Tensor:
    """Candidate references (B, C, T+1, 4) [x, y, heading, speed] along ``route``.

    Args:
        state0: (B, 4) ego [x, y, heading, speed].
        route: (B, P, 2) route polylines (padding: repeat the last point).
        speed: [m/s] desired speed, float or (B,).
        fractions: one candidate per target speed ``speed · fraction``.
        accel: [m/s²] largest speed change per second of a candidate's profile.
        lateral_time: [s] the ego's offset from the route eases to 0 over this.
        stop: (B,) [m] arc length along ``route`` where the ego's centre stops at the
            line (NaN or None: no line); brake [m/s²] the ego's braking bound and
            box_fraction the least target past the point of no return (module docstring).
    """
    B = state0.shape[0]
    kw = dict(dtype=state0.dtype, device=state0.device)
    proj = project_to_polyline(state0[:, None, :2], route[:, None], segments(route[:, None]))
    s0, d0 = proj.s[:, 0], proj.lateral[:, 0]  # (B,)
    target = torch.as_tensor(speed, **kw).expand(B)[:, None] * torch.tensor(fractions, **kw)  # (B, C)
    C = target.shape[1]
    v = state0[:, 3:4].clamp_min(0.0).expand(B, C)
    left = None  # (B, C) distance to the stop point while the ego can still stop there
    if stop is not None:
        d = torch.as_tensor(stop, **kw).expand(B) - s0  # (B,)
        v0 = v[:, 0]
        can_stop = torch.isfinite(d) & (d >= 0) & (v0 * v0 <= 2.0 * brake * d)
        committed = torch.isfinite(d) & ~can_stop
        floor = torch.as_tensor(speed, **kw).expand(B) * box_fraction
        target = torch.where(committed[:, None], torch.maximum(target, floor[:, None]), target)
        # the deceleration a stop at the line needs now, never below accel
        need = torch.where(can_stop, v0 * v0 / (2.0 * d.clamp_min(1e-6)), torch.zeros_like(v0))
        b_line = need.clamp_min(accel)[:, None]
        holds = can_stop[:, None] & (target < floor[:, None])  # (B, C) the candidates that stop at the line
        left = torch.where(holds, d[:, None], torch.full_like(target, math.inf))
    speeds, dist = [v], [torch.zeros_like(v)]
    for _ in range(horizon):
        nv = v + (target - v).clamp(-accel * dt, accel * dt)
        if left is not None:  # no faster than a stop at the line allows (inf where there is none)
            room = (left - dist[-1] - 0.5 * v * dt).clamp_min(0.0)  # the step's trapezoid covers v dt / 2 at once
            cap = torch.sqrt(2.0 * b_line * room)
            nv = torch.minimum(nv, torch.maximum(cap, (v - b_line * dt).clamp_min(0.0)))
        dist.append(dist[-1] + 0.5 * (v + nv) * dt)
        v = nv
        speeds.append(v)
    s = s0[:, None, None] + torch.stack(dist, -1)  # (B, C, T+1)
    pos, head = interpolate_polyline(route[:, None].expand(B, C, *route.shape[1:]), s,
                                     segments(route[:, None].expand(B, C, *route.shape[1:])))
    t = torch.arange(horizon + 1, **kw) * dt
    ramp = (t / max(lateral_time, 1e-9)).clamp(0.0, 1.0)
    d = d0[:, None, None] * (1.0 - ramp * ramp * (3.0 - 2.0 * ramp))
    normal = torch.stack([-torch.sin(head), torch.cos(head)], -1)
    xy = pos + d[..., None] * normal
    return torch.cat([xy, head[..., None], torch.stack(speeds, -1)[..., None]], dim=-1)
