"""Initial guesses solved side by side, one batch row each.

Local optima matter (merge in front of a vehicle or behind it), and batching
several starts per scene is nearly free here, so the planner keeps the best.
"""
from __future__ import annotations

from typing import Optional

import torch

from ..tracking import wrap_angle

Tensor = torch.Tensor

_INSIDE = 0.98  # reference controls are kept this far inside the bounds (the squash's inverse is finite there)


def shift_controls(controls: Tensor) -> Tensor:
    """Warm start for the next step: drop u(0), repeat the last control. (B, T, 2) -> (B, T, 2)"""
    return torch.cat([controls[:, 1:], controls[:, -1:]], dim=1)


def reference_controls(reference: Tensor, dt: float, accel_bounds: tuple[float, float],
                       yaw_bounds: tuple[float, float]) -> Tensor:
    """The controls that drive the unicycle along a reference's own speeds and headings.

    a_t = (v_{t+1} - v_t) / dt and ω_t = wrap(θ_{t+1} - θ_t) / dt, kept 2 % inside the
    bounds. Exact for a reference rolled out from controls inside them; below the turn
    speed the planner's model turns at less than ω_t (:mod:`torchprobe.dynamics`).
    reference: (..., T+1, 4) [x, y, heading, speed] -> (..., T, 2) [acceleration, yaw rate]
    """
    step = (reference[..., 1:, :] - reference[..., :-1, :])[..., [3, 2]]  # (..., T, 2): dv, dθ (a copy)
    step[..., 1] = wrap_angle(step[..., 1])
    (lo, hi), (ylo, yhi) = accel_bounds, yaw_bounds
    c = torch.tensor([0.5 * (lo + hi), 0.5 * (ylo + yhi)], dtype=step.dtype, device=step.device)
    h = _INSIDE * torch.tensor([0.5 * (hi - lo), 0.5 * (yhi - ylo)], dtype=step.dtype, device=step.device)
    return torch.clamp(step / dt, c - h, c + h)


def initial_guesses(names: tuple[str, ...], warm_start: Tensor | None, batch_size: int, horizon: int,
                    accel_bounds: tuple[float, float], yaw_bounds: tuple[float, float], dtype, device,
                    reference: Optional[Tensor] = None, dt: float = 0.1) -> Tensor:
    """Stack the named guesses: (B, G, T, 2), or (B, C, G, T, 2) given ``reference (B, C, T+1, 4)``.

    warm: ``warm_start (B, T, 2)`` (already shifted by the caller), or coast without one;
    reference: :func:`reference_controls` of each candidate reference (requires ``reference``);
    coast: zero controls; brake / accelerate: 60 % of the acceleration bound;
    left / right: a yaw-rate doublet (about one lane change) at 40 % of the bound.
    """
    B, T = batch_size, horizon
    C = 1 if reference is None else reference.shape[1]
    zeros = torch.zeros(B, C, T, 2, dtype=dtype, device=device)
    t = torch.arange(T, device=device)
    doublet = torch.where(t < T // 2, 1.0, -1.0).to(dtype)
    ref_u = None
    if reference is not None and "reference" in names:
        ref_u = reference_controls(reference.to(dtype=dtype, device=device), dt, accel_bounds, yaw_bounds)
    out = []
    for name in names:
        u = zeros.clone()
        if name == "warm":
            if warm_start is not None:
                u = warm_start.to(dtype=dtype, device=device)[:, None].expand(B, C, T, 2).clone()
        elif name == "reference":
            if ref_u is None:
                raise ValueError("guesses: the 'reference' guess needs the candidate references")
            u = ref_u.clone()
        elif name == "brake":
            u[..., 0] = 0.6 * accel_bounds[0]
        elif name == "accelerate":
            u[..., 0] = 0.6 * accel_bounds[1]
        elif name == "left":
            u[..., 1] = -0.4 * yaw_bounds[1] * doublet  # y points down on screen in highway-env: left is -y
        elif name == "right":
            u[..., 1] = 0.4 * yaw_bounds[1] * doublet
        elif name != "coast":
            raise ValueError(f"guesses: unknown guess {name!r}")
        out.append(u)
    stacked = torch.stack(out, dim=2)  # (B, C, G, T, 2)
    return stacked if reference is not None else stacked[:, 0]
