"""Vectorised rollout vs a plain Python loop written here (DESIGN.md item 1)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchprobe.dynamics import applied_controls, rollout, rollout_loop, yaw_authority


def python_rollout(state0, controls, dt=0.1, clamp_speed=True, turn_speed=0.0):
    """Plain float64 Python loop, scene by scene, step by step:
    x+ = x + dt [v cos th, v sin th, s(v) w, a], speed clamped at 0 after each step,
    s(v) = min(1, max(v, 0) / turn_speed) (1 without a turn speed)."""
    state0 = np.asarray(state0, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    B, T, _ = controls.shape
    out = np.zeros((B, T + 1, 4))
    for b in range(B):
        x, y, th, v = (float(s) for s in state0[b])
        out[b, 0] = (x, y, th, v)
        for t in range(T):
            a, w = float(controls[b, t, 0]), float(controls[b, t, 1])
            if turn_speed > 0:
                w *= min(max(v, 0.0) / turn_speed, 1.0)
            x, y, th, v = (x + dt * v * math.cos(th), y + dt * v * math.sin(th), th + dt * w, v + dt * a)
            if clamp_speed and v < 0.0:
                v = 0.0
            out[b, t + 1] = (x, y, th, v)
    return out


TOL = {torch.float64: dict(rtol=1e-10, atol=1e-10), torch.float32: dict(rtol=1e-4, atol=1e-4)}


def _random_inputs(rng, B, T, brake=False):
    state0 = np.stack([rng.uniform(-5, 5, B), rng.uniform(-5, 5, B), rng.uniform(-np.pi, np.pi, B),
                       rng.uniform(0.0, 10.0, B)], -1)
    acc = rng.uniform(-6.0, 3.0, (B, T)) if brake else rng.uniform(-1.0, 1.0, (B, T))
    yaw = rng.uniform(-0.5, 0.5, (B, T))
    return state0, np.stack([acc, yaw], -1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("B", [1, 3, 16])
@pytest.mark.parametrize("T", [1, 5, 25])
@pytest.mark.parametrize("brake", [False, True])
def test_rollout_matches_python_loop(rng, dtype, B, T, brake):
    state0, controls = _random_inputs(rng, B, T, brake)
    ref = python_rollout(state0, controls)
    got = rollout(torch.tensor(state0, dtype=dtype), torch.tensor(controls, dtype=dtype))
    assert got.shape == (B, T + 1, 4) and got.dtype == dtype
    np.testing.assert_allclose(got.double().numpy(), ref, **TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_full_brake_to_stop_then_accelerate(dtype):
    """Speed 2 m/s, brake at -5 m/s^2 for 10 steps (would reach -3 m/s unclamped), then
    accelerate at +2 m/s^2: speed must hit exactly 0, stay there while braking, then
    rise from 0 (not from -3)."""
    T = 20
    controls = np.zeros((1, T, 2))
    controls[0, :10, 0] = -5.0
    controls[0, 10:, 0] = 2.0
    controls[0, :, 1] = 0.1
    state0 = np.array([[1.0, -2.0, 0.3, 2.0]])
    ref = python_rollout(state0, controls)
    got = rollout(torch.tensor(state0, dtype=dtype), torch.tensor(controls, dtype=dtype)).double().numpy()
    np.testing.assert_allclose(got, ref, **TOL[dtype])
    v = got[0, :, 3]
    assert np.all(v >= 0)
    np.testing.assert_allclose(v[4:11], 0.0, atol=1e-6)  # stopped after 4 steps of braking
    np.testing.assert_allclose(v[11:], 0.2 * np.arange(1, T - 9), atol=1e-5)
    # while stopped the position does not move
    np.testing.assert_allclose(got[0, 5:12, :2], got[0, 5:6, :2].repeat(7, 0), atol=1e-6)
    # unclamped: the car reverses, and differs from the clamped rollout
    ref_nc = python_rollout(state0, controls, clamp_speed=False)
    got_nc = rollout(torch.tensor(state0, dtype=dtype), torch.tensor(controls, dtype=dtype), clamp_speed=False)
    np.testing.assert_allclose(got_nc.double().numpy(), ref_nc, **TOL[dtype])
    assert got_nc[0, 10, 3] < -2.9


def test_repeated_stop_and_go(rng):
    """Several stops in one horizon (the reflected walk re-hits zero)."""
    T = 40
    acc = np.tile(np.r_[np.full(5, -8.0), np.full(5, 3.0)], 4)
    controls = np.stack([acc, rng.uniform(-0.3, 0.3, T)], -1)[None]
    state0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    ref = python_rollout(state0, controls)
    got = rollout(torch.tensor(state0), torch.tensor(controls)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)
    assert (ref[0, :, 3] == 0).sum() >= 8


@pytest.mark.parametrize("clamp", [True, False])
def test_rollout_matches_library_loop_too(rng, clamp):
    state0, controls = _random_inputs(rng, 4, 12, brake=True)
    a = rollout(torch.tensor(state0), torch.tensor(controls), clamp_speed=clamp)
    b = rollout_loop(torch.tensor(state0), torch.tensor(controls), clamp_speed=clamp)
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.25])
def test_rollout_dt(rng, dt):
    state0, controls = _random_inputs(rng, 3, 10, brake=True)
    ref = python_rollout(state0, controls, dt=dt)
    got = rollout(torch.tensor(state0), torch.tensor(controls), dt=dt).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)


def test_rollout_first_state_is_start_and_straight_line(rng):
    state0 = torch.tensor([[3.0, 4.0, 0.0, 5.0]], dtype=torch.float64)
    controls = torch.zeros(1, 10, 2, dtype=torch.float64)
    s = rollout(state0, controls, dt=0.1)
    torch.testing.assert_close(s[:, 0], state0)
    torch.testing.assert_close(s[0, :, 0], 3.0 + 0.5 * torch.arange(11, dtype=torch.float64))
    torch.testing.assert_close(s[0, :, 1], torch.full((11,), 4.0, dtype=torch.float64))


def test_rollout_gradcheck_away_from_kink():
    g = torch.Generator().manual_seed(0)
    state0 = torch.tensor([[0.5, -0.2, 0.3, 4.0], [0.0, 1.0, -0.4, 6.0]], dtype=torch.float64, requires_grad=True)
    controls = (0.5 * torch.randn(2, 6, 2, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda s, u: rollout(s, u, 0.1), (state0, controls), eps=1e-6, atol=1e-6)


def test_rollout_gradient_zero_while_stopped():
    """With the speed clamped at 0, acceleration while stopped and braking does not move the car."""
    state0 = torch.tensor([[0.0, 0.0, 0.0, 0.5]], dtype=torch.float64)
    controls = torch.zeros(1, 10, 2, dtype=torch.float64)
    controls[0, :, 0] = -5.0
    controls.requires_grad_()
    s = rollout(state0, controls)
    s[0, -1, 0].backward()
    g = controls.grad[0, :, 0]
    assert torch.isfinite(controls.grad).all()
    # the car stops during step 0 (0.5 - 0.5 = 0): later braking has no effect on x
    assert torch.all(g[1:] == 0)


def test_standstill_gradient_is_the_right_derivative():
    """Stopped with zero acceleration, the gradient is the one-sided (push forward)
    derivative, not 0: a planner at a standstill can find its way to drive off."""
    state0 = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    controls = torch.zeros(1, 8, 2, dtype=torch.float64, requires_grad=True)
    rollout(state0, controls)[0, -1, 0].backward()
    g = controls.grad[0, :, 0]
    eps = 1e-7
    for k in range(8):
        bumped = controls.detach().clone()
        bumped[0, k, 0] += eps
        fd = (rollout(state0, bumped)[0, -1, 0] - rollout(state0, controls.detach())[0, -1, 0]) / eps
        assert float(g[k]) == pytest.approx(float(fd), rel=1e-5, abs=1e-12)
    assert (g[:-1] > 0).all()  # every acceleration but the last moves the car by the end


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_negative_initial_speed(dtype):
    """The simulator's ego may report a small negative speed (highway-env reverses);
    states[:, 0] must still equal state0 and the first step must use it, as a
    step-by-step max(0, ·) would."""
    state0 = np.array([[0.0, 0.0, 0.2, -1.0], [1.0, 2.0, -0.1, -0.3]])
    controls = np.zeros((2, 6, 2))
    controls[:, :, 0] = [[5.0] * 6, [-1.0] * 3 + [4.0] * 3]
    ref = python_rollout(state0, controls)
    got = rollout(torch.tensor(state0, dtype=dtype), torch.tensor(controls, dtype=dtype))
    np.testing.assert_allclose(got[:, 0].double().numpy(), state0, **TOL[dtype])
    np.testing.assert_allclose(got.double().numpy(), ref, **TOL[dtype])


# ---------------------------------------------------------------- the yaw authority


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("turn_speed", [0.0, 2.8, 7.0])
def test_turn_speed_rollout_matches_python_loop(rng, dtype, turn_speed):
    # speeds from 0 to 10 m/s, braking to standstill and starting again: every branch of s(v)
    state0, controls = _random_inputs(rng, 16, 25, brake=True)
    state0[:4, 3] = [0.0, 0.5, 2.8, 7.0]
    ref = python_rollout(state0, controls, turn_speed=turn_speed)
    for fn in (rollout, rollout_loop):
        got = fn(torch.tensor(state0, dtype=dtype), torch.tensor(controls, dtype=dtype), turn_speed=turn_speed)
        np.testing.assert_allclose(got.double().numpy(), ref, **TOL[dtype])


def test_yaw_authority_closed_form():
    v = torch.tensor([-1.0, 0.0, 0.7, 1.4, 2.8, 5.0], dtype=torch.float64)
    torch.testing.assert_close(yaw_authority(v, 2.8), torch.tensor([0.0, 0.0, 0.25, 0.5, 1.0, 1.0],
                                                                  dtype=torch.float64))
    assert torch.equal(yaw_authority(v, 0.0), torch.ones_like(v))


def test_a_standstill_cannot_turn_and_turning_grows_with_speed():
    """At rest with full yaw the heading stays; accelerating from rest at a m/s², the heading
    after T steps is dt Σ_t ω min(1, a t dt / v_turn) (written out)."""
    dt, T, w, a, vt = 0.1, 25, 0.5, 2.0, 2.8
    s0 = torch.tensor([[0.0, 0.0, 0.3, 0.0]], dtype=torch.float64)
    u = torch.zeros(1, T, 2, dtype=torch.float64)
    u[..., 1] = w
    held = rollout(s0, u, dt, turn_speed=vt)
    assert torch.all(held[0, :, 2] == 0.3) and torch.all(held[0, :, :2] == 0)
    u[..., 0] = a
    go = rollout(s0, u, dt, turn_speed=vt)
    expect = 0.3 + dt * sum(w * min(1.0, a * t * dt / vt) for t in range(T))
    assert float(go[0, -1, 2]) == pytest.approx(expect, rel=1e-12)
    assert float(go[0, -1, 2]) < 0.3 + dt * T * w  # the unicycle would turn more


def test_applied_controls_roll_out_to_the_same_states(rng):
    state0, controls = _random_inputs(rng, 8, 25, brake=True)
    s0, u = torch.tensor(state0), torch.tensor(controls)
    states = rollout(s0, u, 0.1, turn_speed=2.8)
    applied = applied_controls(u, states, 2.8)
    torch.testing.assert_close(rollout(s0, applied, 0.1), states, rtol=1e-12, atol=1e-12)
    # |applied yaw| <= the bound scaled by v / v_turn; acceleration unchanged
    assert torch.all(applied[..., 1].abs() <= 0.5 * (states[:, :-1, 3] / 2.8).clamp(max=1.0) + 1e-12)
    assert torch.equal(applied[..., 0], u[..., 0])


def test_turn_speed_rollout_gradcheck_below_and_above_the_turn_speed():
    g = torch.Generator().manual_seed(1)
    # 1.0 and 2.0 m/s stay below 2.8 over 6 steps of |a| <= 1; 6 m/s above it
    state0 = torch.tensor([[0.5, -0.2, 0.3, 1.0], [0.0, 1.0, -0.4, 2.0], [0.0, 0.0, 0.1, 6.0]],
                          dtype=torch.float64, requires_grad=True)
    controls = (0.4 * torch.randn(3, 6, 2, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda s, u: rollout(s, u, 0.1, turn_speed=2.8), (state0, controls),
                                    eps=1e-6, atol=1e-6)
