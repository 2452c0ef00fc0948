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

Shapes: B scenes, P route points, T horizon steps, C = len(fractions).
"""
from __future__ import annotations

import torch

from ..predictors.lanes import interpolate_polyline, project_to_polyline, segments

Tensor = torch.Tensor


def route_reference(state0: Tensor, route: Tensor, horizon: int, dt: float, speed: Tensor | float,
                    fractions: tuple[float, ...] = (1.0, 0.5, 0.0), accel: float = 2.0,
                    lateral_time: float = 2.0) -> Tensor:
    """Candidate references (B, C, T+1, 4) [x, y, heading, speed] along ``route``.

    Args:
        state0: (B, 4) ego [x, y, heading, speed].
        route: (B, P, 2) route polylines (padding: repeat the last point).
        speed: [m/s] desired speed, float or (B,).
        fractions: one candidate per target speed ``speed · fraction``.
        accel: [m/s²] largest speed change per second of a candidate's profile.
        lateral_time: [s] the ego's offset from the route eases to 0 over this.
    """
    B = state0.shape[0]
    kw = dict(dtype=state0.dtype, device=state0.device)
    proj = project_to_polyline(state0[:, None, :2], route[:, None], segments(route[:, None]))
    s0, d0 = proj.s[:, 0], proj.lateral[:, 0]  # (B,)
    target = torch.as_tensor(speed, **kw).expand(B)[:, None] * torch.tensor(fractions, **kw)  # (B, C)
    C = target.shape[1]
    v = state0[:, 3:4].clamp_min(0.0).expand(B, C)
    speeds, dist = [v], [torch.zeros_like(v)]
    for _ in range(horizon):
        nv = v + (target - v).clamp(-accel * dt, accel * dt)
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
