"""Control bounds by smooth squashing: u = c + h tanh(z), z unconstrained.

Adam then works on z; every iterate respects the bounds exactly, and the
gradient vanishes smoothly at the bounds instead of being cut by a clamp.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def centre_half(bounds: Tensor) -> tuple[Tensor, Tensor]:
    """``bounds (U, 2)`` [low, high] -> centre (U,), half-width (U,)."""
    return 0.5 * (bounds[:, 0] + bounds[:, 1]), 0.5 * (bounds[:, 1] - bounds[:, 0])


def squash(z: Tensor, bounds) -> Tensor:
    """z: (..., U) -> controls (..., U) within ``bounds (U, 2)`` [low, high], or
    within a precomputed ``(centre, half)`` pair (the solver's inner loop)."""
    c, h = bounds if isinstance(bounds, tuple) else centre_half(bounds)
    return c + h * torch.tanh(z)


def unsquash(u: Tensor, bounds, margin: float = 1e-3) -> Tensor:
    """Inverse of :func:`squash` (``bounds`` as there); controls at or past a bound map
    just inside it."""
    c, h = bounds if isinstance(bounds, tuple) else centre_half(bounds)
    return torch.atanh(((u - c) / h).clamp(-1 + margin, 1 - margin))
