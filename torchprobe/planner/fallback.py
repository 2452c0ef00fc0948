"""The straight-ahead plans the planner falls back on: braking when a solve produced
anything non-finite, and the safety layer's escapes when no solved plan passed its check."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config import SafetyConfig
from ..dynamics import rollout
from ..safety.layer import agent_bodies, check_plans
from ..types import GaussianMixture

Tensor = torch.Tensor


def constant_plan(state0: Tensor, horizon: int, dt: float, accel: float) -> tuple[Tensor, Tensor]:
    """Straight ahead (no yaw) at a constant acceleration ``accel`` [m/s²], braking
    stopping at standstill.

    state0: (B, 4) -> controls (B, T, 2), states (B, T+1, 4). A non-finite
    start state is replaced by zeros so the plan itself is always finite.
    """
    s0 = torch.where(torch.isfinite(state0), state0, torch.zeros_like(state0))
    controls = torch.zeros(s0.shape[0], horizon, 2, dtype=s0.dtype, device=s0.device)
    controls[..., 0] = accel
    return controls, rollout(s0, controls, dt)


def braking_plan(state0: Tensor, horizon: int, dt: float, decel: float) -> tuple[Tensor, Tensor]:
    """Straight-line braking at ``decel`` [m/s²] to a stop (:func:`constant_plan`)."""
    return constant_plan(state0, horizon, dt, -abs(decel))


def fallback_accels(decel: float, brake: float, accel: float) -> tuple[float, ...]:
    """[m/s²] The safety layer's fallbacks in order of preference: brake gently
    (``decel``), hold the speed, brake at the bound (``brake``), clear ahead at the
    acceleration bound (``accel``; left out when it is not above 0). Index 2 is
    always the braking bound."""
    return (-abs(decel), 0.0, -abs(brake)) + ((float(accel),) if accel > 0 else ())


@dataclass
class Escape:
    """The safety layer's fallback for B scenes.

    Fields: controls (B, T, 2), states (B, T+1, 4); ok (B,) it passes the final check;
    margin (B,) [m] its smallest margin to a guarded mode (:class:`SafetyCheck`);
    accel (B,) [m/s²] the acceleration it holds.
    """

    controls: Tensor
    states: Tensor
    ok: Tensor
    margin: Tensor
    accel: Tensor


def escape_plan(state0: Tensor, prediction: GaussianMixture, cfg: SafetyConfig, accels: tuple[float, ...],
                brake: float, dt: float, native: bool = False) -> Escape:
    """Straight ahead at one of ``accels`` (:func:`fallback_accels`): per scene the first
    that passes the final check (:func:`check_plans`); where none does, the one with the
    largest margin, the braking bound ``accels[2]`` first among equals. Braking alone is no
    escape from a follower close behind, nor standing still from a car that turns into the
    ego. state0 (B, 4), prediction (B, N, K, T, ·); brake [m/s²] the braking bound."""
    T = prediction.means.shape[-2]
    B = state0.shape[0]
    bodies = agent_bodies(prediction.means, cfg, dt)
    us, xs, passes, gaps = [], [], [], []
    for a in accels:
        u, x = constant_plan(state0, T, dt, a)
        res = check_plans(x, prediction, cfg, brake, dt, bodies, native=native)
        us.append(u)
        xs.append(x)
        passes.append(res.ok)
        gaps.append(res.min_margin)
    ok, gap = torch.stack(passes), torch.stack(gaps)  # (A, B)
    first_ok = ok.to(torch.int8).argmax(0)  # argmax returns the first maximum
    order = torch.tensor([2] + [i for i in range(len(accels)) if i != 2], device=state0.device)
    widest = order[gap[order].argmax(0)]
    pick = torch.where(ok.any(0), first_ok.to(widest.dtype), widest)
    rows = torch.arange(B, device=state0.device)
    return Escape(controls=torch.stack(us)[pick, rows], states=torch.stack(xs)[pick, rows], ok=ok.any(0),
                  margin=gap[pick, rows], accel=torch.tensor(accels, dtype=state0.dtype, device=state0.device)[pick])
