"""The straight-ahead plans the planner falls back on: braking when a solve produced
anything non-finite, and the safety layer's escapes when no solved plan passed its check."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..config import SafetyConfig
from ..dynamics import applied_controls, rollout
from ..safety.layer import agent_bodies, check_plans
from ..tracking import wrap_angle
from ..types import GaussianMixture

Tensor = torch.Tensor


def constant_plan(state0: Tensor, horizon: int, dt: float, accel: float,
                  yaw: Optional[Tensor] = None, turn_speed: float = 0.0) -> tuple[Tensor, Tensor]:
    """Straight ahead (no yaw, or the commanded yaw rates ``yaw (B, T)``, applied with the
    yaw authority of ``turn_speed``, :mod:`torchprobe.dynamics`) at a constant acceleration
    ``accel`` [m/s²], braking stopping at standstill.

    state0: (B, 4) -> controls (B, T, 2) applied, states (B, T+1, 4). A non-finite
    start state is replaced by zeros so the plan itself is always finite.
    """
    s0 = torch.where(torch.isfinite(state0), state0, torch.zeros_like(state0))
    controls = torch.zeros(s0.shape[0], horizon, 2, dtype=s0.dtype, device=s0.device)
    controls[..., 0] = accel
    if yaw is not None:
        controls[..., 1] = torch.nan_to_num(yaw)
    states = rollout(s0, controls, dt, turn_speed=turn_speed)
    return applied_controls(controls, states, turn_speed), states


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


#: [s] how fast a steered escape turns its heading to its target (the error decays as
#: (1 - dt / tau)^t, the yaw rate within its bound)
ESCAPE_TURN_TAU = 0.5
#: [rad] the retreating escape's heading away from the side the ego is turning to,
#: relative to the road: back towards the lane it came from (2.2 m sideways in 2.5 s at 6 m/s)
RETREAT_HEADING = 0.15
#: [rad] below this heading error to the road the steered escapes are the straight ones
_ALIGNED = 0.02


def steered_yaw(heading: Tensor, target: Tensor, horizon: int, dt: float, yaw_bounds: tuple[float, float]) -> Tensor:
    """Yaw rates (B, T) that turn ``heading (B,)`` to ``target (B,)`` [rad], the error
    decaying with :data:`ESCAPE_TURN_TAU`, within ``yaw_bounds``."""
    err = wrap_angle(heading - target)
    decay = (1 - dt / ESCAPE_TURN_TAU) ** torch.arange(horizon, dtype=heading.dtype, device=heading.device)
    return (-(err[:, None] * decay) / ESCAPE_TURN_TAU).clamp(*yaw_bounds)


def escape_plan(state0: Tensor, prediction: GaussianMixture, cfg: SafetyConfig, accels: tuple[float, ...],
                brake: float, dt: float, road_heading: Optional[Tensor] = None,
                yaw_bounds: tuple[float, float] = (-0.5, 0.5), turn_speed: float = 0.0) -> Escape:
    """Straight ahead at one of ``accels`` (:func:`fallback_accels`), per scene by the final
    check (:func:`check_plans`): the first that passes it; else the first that keeps the
    ego's body out of every guarded mode along the horizon and fails only the terminal
    condition (a predicted contact is worse than a stop distance short beyond the horizon);
    else the one whose first contact comes latest, the braking bound ``accels[2]`` first
    among equals. Braking alone is no escape from a follower close behind, nor standing
    still in the path of a crossing car. state0 (B, 4), prediction (B, N, K, T, ·); brake
    [m/s²] the braking bound. The torch check (the native one has no contact times): the
    fallback runs only where no solved plan passed.

    With ``road_heading (B,)`` [rad] (the reference's), each acceleration is also tried
    steered, after every straight one: turning to the road's heading, then retreating
    :data:`RETREAT_HEADING` beyond it. Straight ahead from halfway into a merge keeps
    driving into the lane, between a follower and a leader (lane-change Monte Carlo).
    The steered escapes turn with the yaw authority of ``turn_speed`` [m/s]: none at a standstill.
    """
    T = prediction.means.shape[-2]
    B = state0.shape[0]
    bodies = agent_bodies(prediction.means, cfg, dt)
    yaws = [None]
    if road_heading is not None:
        road = road_heading.to(state0)
        heading = torch.where(torch.isfinite(state0[:, 2]), state0[:, 2], road)
        err = wrap_angle(heading - road)
        away = torch.where(err.abs() > _ALIGNED, -torch.sign(err) * RETREAT_HEADING, torch.zeros_like(err))
        yaws += [steered_yaw(heading, road, T, dt, yaw_bounds), steered_yaw(heading, road + away, T, dt, yaw_bounds)]
    us, xs, res = [], [], []
    for yaw in yaws:
        for a in accels:
            u, x = constant_plan(state0, T, dt, a, yaw, turn_speed)
            us.append(u)
            xs.append(x)
            res.append(check_plans(x, prediction, cfg, brake, dt, bodies))
    ok = torch.stack([r.ok for r in res])  # (A, B)
    clear = torch.stack([r.footprint_ok for r in res])
    first_hit = torch.stack([r.first_hit for r in res])
    gap = torch.stack([r.min_margin for r in res])
    # argmax returns the first maximum: the preference order among equals
    first_ok = ok.to(torch.int8).argmax(0)
    first_clear = clear.to(torch.int8).argmax(0)
    order = torch.tensor([2] + [i for i in range(len(us)) if i != 2], device=state0.device)
    latest = order[first_hit[order].argmax(0)]
    pick = torch.where(ok.any(0), first_ok, torch.where(clear.any(0), first_clear, latest))
    rows = torch.arange(B, device=state0.device)
    held = torch.tensor(accels * len(yaws), dtype=state0.dtype, device=state0.device)
    return Escape(controls=torch.stack(us)[pick, rows], states=torch.stack(xs)[pick, rows], ok=ok.any(0),
                  margin=gap[pick, rows], accel=held[pick])
