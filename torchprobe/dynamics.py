"""Ego dynamics (DESIGN.md item 1): Euler-discretised unicycle,

    x+ = x + dt * [v cos θ, v sin θ, s(v) ω, a],   state [x, y, θ, v], control [a, ω],

with the yaw authority s(v) = min(1, v / turn_speed) (1 when ``turn_speed`` is 0, the
paper's unicycle). A car cannot turn on the spot: the scenes' ego, a kinematic
bicycle, turns at most at v sin β_max / (L/2), and a unicycle that believes it can
straighten at a standstill stopped at the intersection's line with its nose in the
crossing traffic's sweep (docs/planners.md). The planner's controls are the commanded
[a, ω]; :func:`applied_controls` gives the [a, s(v) ω] the model actually applies, which
is what the vehicle is sent.

The rollout is vectorised over time with cumulative sums instead of a Python
loop over T (about 4x faster at T = 25 on CPU, and one autograd node per op
instead of T).
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def _reflected_cumsum(v0: Tensor, dv: Tensor) -> Tensor:
    """Speeds of the recursion v_{t+1} = max(0, v_t + dv_t), all t at once.

    Lindley's closed form for a walk reflected at zero: with S_t = v0 + Σ_{s<t} dv_s,
    v_t = S_t - min(0, min_{1<=s<=t} S_s) for t >= 1. Exact, not an approximation;
    v_0 = v0 is kept as given (even if negative).

    v0: (...,), dv: (..., T) -> (..., T+1)
    """
    s = v0[..., None] + torch.cumsum(dv, dim=-1)  # S_1 .. S_T
    m = torch.cummin(s, dim=-1).values
    # min(0, m) with the tie m = 0 sent to the constant branch: at a standstill with
    # zero acceleration (S = 0 throughout) clamp() would pass the gradient through
    # m and cancel it (v = S - S = 0 for any small push), so a planner that had
    # stopped could never find the gradient to drive off again (measured: the ego
    # waited at the intersection until time ran out). The right derivative instead:
    # pushing the acceleration up moves the car.
    low = torch.where(m < 0, m, torch.zeros_like(m))
    return torch.cat([v0[..., None], s - low], dim=-1)


def yaw_authority(speed: Tensor, turn_speed: float) -> Tensor:
    """s(v) = min(1, v / turn_speed), the fraction of the commanded yaw rate the car
    turns at speed ``speed (...)`` [m/s] (all of it when ``turn_speed`` is 0). Negative
    speeds count as 0."""
    if turn_speed <= 0:
        return torch.ones_like(speed)
    return (speed.clamp(min=0.0) / turn_speed).clamp(max=1.0)


def applied_controls(controls: Tensor, states: Tensor, turn_speed: float) -> Tensor:
    """The controls (B, T, 2) the model applies along ``states (B, T+1, 4)``, the rollout
    of the commanded ``controls (B, T, 2)``: the yaw rate times s(v_t). Rolling them out
    with ``turn_speed`` 0 gives the same states."""
    if turn_speed <= 0:
        return controls
    s = yaw_authority(states[..., :-1, 3], turn_speed)
    return torch.stack([controls[..., 0], controls[..., 1] * s], dim=-1)


def rollout(state0: Tensor, controls: Tensor, dt: float = 0.1, clamp_speed: bool = True,
            turn_speed: float = 0.0) -> Tensor:
    """Roll the ego dynamics forward.

    Args:
        state0: (B, S=4) initial states [x, y, heading, speed].
        controls: (B, T, U=2) commanded [acceleration, yaw rate].
        dt: step [s].
        clamp_speed: keep speed >= 0 exactly as a step-by-step ``max(0, ·)`` would
            (the car stops instead of reversing; highway-env's ego would reverse).
        turn_speed: [m/s] below it the yaw rate applied shrinks with the speed
            (:func:`yaw_authority`); 0: the unicycle turns at any speed.

    Returns:
        states: (B, T+1, S=4), ``states[:, 0] == state0``.
    """
    x0, y0, th0, v0 = state0.unbind(-1)
    acc, yaw = controls.unbind(-1)
    zero = torch.zeros_like(x0)[..., None]
    if clamp_speed:
        v = _reflected_cumsum(v0, dt * acc)
    else:
        v = v0[..., None] + dt * torch.cat([zero, torch.cumsum(acc, dim=-1)], dim=-1)
    if turn_speed > 0:
        yaw = yaw * yaw_authority(v[..., :-1], turn_speed)
    th = th0[..., None] + dt * torch.cat([zero, torch.cumsum(yaw, dim=-1)], dim=-1)  # (B, T+1)
    # position at t+1 uses speed and heading at t (explicit Euler)
    vx = v[..., :-1] * torch.cos(th[..., :-1])
    vy = v[..., :-1] * torch.sin(th[..., :-1])
    x = x0[..., None] + dt * torch.cat([zero, torch.cumsum(vx, dim=-1)], dim=-1)
    y = y0[..., None] + dt * torch.cat([zero, torch.cumsum(vy, dim=-1)], dim=-1)
    return torch.stack([x, y, th, v], dim=-1)


def rollout_loop(state0: Tensor, controls: Tensor, dt: float = 0.1, clamp_speed: bool = True,
                 turn_speed: float = 0.0) -> Tensor:
    """Reference step-by-step rollout (same signature as :func:`rollout`).

    Kept as the independent reference the tests compare :func:`rollout` against.
    """
    states = [state0]
    s = state0
    for t in range(controls.shape[-2]):
        x, y, th, v = s.unbind(-1)
        a, w = controls[..., t, :].unbind(-1)
        if turn_speed > 0:
            w = w * yaw_authority(v, turn_speed)
        v_next = v + dt * a
        if clamp_speed:
            v_next = v_next.clamp(min=0.0)
        s = torch.stack([x + dt * v * torch.cos(th), y + dt * v * torch.sin(th), th + dt * w, v_next], dim=-1)
        states.append(s)
    return torch.stack(states, dim=-2)
