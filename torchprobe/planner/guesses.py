"""Initial guesses solved side by side, one batch row each.

Local optima matter (merge in front of a vehicle or behind it), and batching
several starts per scene is nearly free here, so the planner keeps the best.
"""
from __future__ import annotations

from typing import Optional

import torch

from ..config import PLANNER_GUESSES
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
    for name in names:  # before any tensor work: a typo fails fast
        if name not in PLANNER_GUESSES:
            raise ValueError(f"guesses: unknown guess {name!r}")
    if "reference" in names and reference is None:
        raise ValueError("guesses: the 'reference' guess needs the candidate references")
    # one tensor filled in place: a one-scene replan is bound by the count of small torch calls
    out = torch.zeros(B, C, len(names), T, 2, dtype=dtype, device=device)
    for g, name in enumerate(names):
        if name == "warm":
            if warm_start is not None:
                out[:, :, g] = warm_start.to(dtype=dtype, device=device)[:, None]
        elif name == "reference":
            out[:, :, g] = reference_controls(reference.to(dtype=dtype, device=device), dt, accel_bounds, yaw_bounds)
        elif name == "brake":
            out[:, :, g, :, 0] = 0.6 * accel_bounds[0]
        elif name == "accelerate":
            out[:, :, g, :, 0] = 0.6 * accel_bounds[1]
        elif name in ("left", "right"):
            # a yaw-rate doublet; y points down on screen in highway-env: left is -y
            sign = -1.0 if name == "left" else 1.0
            out[:, :, g, : T // 2, 1] = sign * 0.4 * yaw_bounds[1]
            out[:, :, g, T // 2:, 1] = -sign * 0.4 * yaw_bounds[1]
    return out if reference is not None else out[:, 0]
