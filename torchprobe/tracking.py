"""Utility (tracking) cost kernel (DESIGN.md item 2): Σ_t |x(t) - x̄(t)|²_Q + |u(t)|²_R, minimised.

The paper's sign and brackets are loose; the whole sum is a penalty.

The position error is taken in world x / y (``frame="world"``, for roads
along +x such as the lane-change scenes) or in the reference's own frame,
along and across its heading θ̄(t) (``frame="reference"``): a route may run in
any direction (the intersection's runs along -y), and there what the weights
mean, "where along the path" versus "how far off it", must not depend on it.
Why not always the reference frame: while the reference eases across lanes its
heading turns, and the along-path error (meters: the ego is free to lag or lead
its reference point) leaks into the across error by sin θ̄ (measured: the
lane-change outcomes of tests/runner/test_outcomes.py change).
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles to (-π, π]."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def utility_cost(states: Tensor, reference: Tensor, controls: Tensor, q: Tensor, r: Tensor,
                 frame: str = "world") -> Tensor:
    """Tracking plus effort cost per scene.

    Args:
        states: (B, T+1, S=4) plan; reference: (B, T+1, S=4). Step 0 is the
            current state and is not penalised.
        controls: (B, T, U=2).
        q: (4,) diagonal of Q [x, y, heading, speed] ("world"), or [along,
            across the reference heading, heading, speed] ("reference");
            r: (2,) diagonal of R.
    Returns:
        (B,)
    """
    err = states[:, 1:] - reference[:, 1:]
    pos = err[..., :2]
    if frame == "reference":
        c, s = torch.cos(reference[:, 1:, 2:3]), torch.sin(reference[:, 1:, 2:3])
        pos = torch.cat([c * err[..., 0:1] + s * err[..., 1:2], -s * err[..., 0:1] + c * err[..., 1:2]], dim=-1)
    elif frame != "world":
        raise ValueError(f"frame: expected 'world' or 'reference', got {frame!r}")
    # heading error wrapped so that +π and -π count as the same heading
    err = torch.cat([pos, wrap_angle(err[..., 2:3]), err[..., 3:]], dim=-1)
    return (err * err * q).sum(dim=(1, 2)) + (controls * controls * r).sum(dim=(1, 2))
