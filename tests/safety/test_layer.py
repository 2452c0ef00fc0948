"""The safety layer's margins, barrier and final check against written-out
references; the planner's use of it (chosen plans never overlap a guarded mode,
batched = one scene at a time, the fallback within the control bounds)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from torchprobe.config import PlannerConfig, SafetyConfig
from torchprobe.planner import Planner
from torchprobe.planner.fallback import ESCAPE_TURN_TAU, constant_plan, escape_plan, fallback_accels, steered_yaw
from torchprobe.safety.geometry import boxes_overlap
from torchprobe.safety.layer import (agent_bodies, barrier, check_plans, cover_radius, follower_entries, footprint_margins,
                                     guarded_modes, rss_margins)
from torchprobe.synthetic import lane_scene, random_scene
from torchprobe.types import EgoState, GaussianMixture

CFG = SafetyConfig()


@pytest.mark.parametrize("circles", [1, 2, 3, 4])
def test_cover_circles_contain_the_box(circles):
    cfg = SafetyConfig(circles=circles)
    r = cover_radius(cfg)
    # every point of the 5 x 2 box is within r of one of the centres, equally spaced
    # slices' middles (-2.5 + (i + 1/2) 5 / C); and r is the least such radius
    centres = -2.5 + (np.arange(circles) + 0.5) * 5.0 / circles
    xs, ys = np.meshgrid(np.linspace(-2.5, 2.5, 201), np.linspace(-1, 1, 41))
    d = np.min([np.hypot(xs - c, ys) for c in centres], axis=0)
    assert d.max() <= r + 1e-12 and d.max() >= r - 1e-9


def test_barrier_values_continuity_and_gradient():
    c0 = 0.5
    g = torch.tensor([1.0, 0.5, 0.25, 0.05], dtype=torch.float64)
    want = [0.0, 0.0, 1.0, 81.0]  # (c0/g - 1)² inside (0.1 c0, c0)
    assert torch.allclose(barrier(g, c0), torch.tensor(want, dtype=torch.float64))
    # value and slope continuous across 0.1 c0 (the quadratic extension) and c0
    for at in (0.05, 0.5):
        lo = torch.tensor(at - 1e-7, dtype=torch.float64, requires_grad=True)
        hi = torch.tensor(at + 1e-7, dtype=torch.float64, requires_grad=True)
        (gl,), (gh,) = (torch.autograd.grad(barrier(x, c0), x) for x in (lo, hi))
        assert abs(float((barrier(lo, c0) - barrier(hi, c0)).detach())) < 1e-3
        assert abs(float(gl - gh)) < 1e-2 * max(1.0, abs(float(gl)))
    # monotone decreasing, finite below contact
    xs = torch.linspace(-2, 1, 301, dtype=torch.float64)
    v = barrier(xs, c0)
    assert torch.isfinite(v).all() and (v[1:] <= v[:-1]).all()
    x = torch.tensor([-0.3, 0.02, 0.1, 0.3, 0.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: barrier(t, c0), (x,))


def _loop_footprint(ego, means, cfg):
    """Circle-pair margins by explicit loops (one pair, one step at a time)."""
    B, N, K, T, _ = means.shape
    r = cover_radius(cfg)
    out = np.zeros((B, N, K, T))
    offs = [-0.5 * cfg.length + (i + 0.5) * cfg.length / cfg.circles for i in range(cfg.circles)]
    for b in range(B):
        for n in range(N):
            for k in range(K):
                for t in range(T):
                    x, y, th = ego[b, t, :3]
                    p = means[b, n, k]
                    step = p[max(t, 1)] - p[max(t, 1) - 1]
                    h = math.atan2(step[1], step[0])
                    best = math.inf
                    for oe in offs:
                        e = (x + oe * math.cos(th), y + oe * math.sin(th))
                        for oa in offs:
                            a = (p[t, 0] + oa * math.cos(h), p[t, 1] + oa * math.sin(h))
                            best = min(best, math.hypot(e[0] - a[0], e[1] - a[1]))
                    out[b, n, k, t] = best - 2 * r
    return out


@pytest.mark.parametrize("circles", [2, 3])
def test_footprint_margins_match_a_loop(circles):
    cfg = SafetyConfig(circles=circles)
    s = random_scene(3, num_agents=2, num_modes=2, horizon=6, dtype=torch.float64, seed=3)
    means = s.prediction.means
    ego = torch.cat([torch.randn(3, 6, 2, dtype=torch.float64) * 5 + torch.tensor([0.0, 4.0]),
                     torch.rand(3, 6, 1, dtype=torch.float64), torch.full((3, 6, 1), 8.0, dtype=torch.float64)], -1)
    got = footprint_margins(ego, agent_bodies(means, cfg, 0.1), cfg)
    ref = _loop_footprint(ego.numpy(), means.numpy(), cfg)
    assert np.allclose(got.numpy(), ref, atol=1e-9)


def test_rss_margin_written_out():
    # ego at 10 m/s behind a mode 30 m ahead at 4 m/s: d_min = 100/10 + 0.1*10 - 16/10
    ego = torch.tensor([[[0.0, 0.0, 0.0, 10.0]]], dtype=torch.float64)
    means = torch.tensor([30.0, 0.5], dtype=torch.float64).expand(1, 1, 1, 1, 2)
    vel = torch.tensor([4.0, 0.0], dtype=torch.float64).expand(1, 1, 1, 1, 2)
    g, ahead = rss_margins(ego, means, vel, CFG, brake=5.0, dt=0.1)
    assert math.isclose(float(g), 30.0 - 5.0 - (10.0 + 1.0 - 1.6), abs_tol=1e-12)
    assert bool(ahead)
    # a car ahead in the next lane (4 m across) is not a leader
    _, ahead = rss_margins(ego, means + torch.tensor([0.0, 3.5], dtype=torch.float64), vel, CFG, 5.0, 0.1)
    assert not bool(ahead)


def test_check_finds_a_plan_into_a_standing_car():
    s = lane_scene([(20.0, 0.0, 0.0)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 10.0))
    t = torch.arange(26, dtype=torch.float64) * 0.1
    into = torch.stack([10.0 * t, 0 * t, 0 * t, torch.full_like(t, 10.0)], -1)[None]  # reaches x = 25 > 15
    stop = torch.stack([torch.clamp(10.0 * t - 2.5 * t * t, max=10.0), 0 * t, 0 * t, (10 - 5 * t).clamp(0)], -1)[None]
    beside = into + torch.tensor([0.0, 4.0, 0.0, 0.0], dtype=torch.float64)
    res = check_plans(torch.cat([into, stop, beside]), GaussianMixture(*(x.expand(3, *x.shape[1:]) for x in (
        s.prediction.means, s.prediction.covs, s.prediction.probs, s.prediction.mask))), CFG, 5.0, 0.1)
    assert res.ok.tolist() == [False, True, True]
    assert res.footprint_ok.tolist() == [False, True, True]
    # a mode below the floor is not guarded
    p = s.prediction
    two = GaussianMixture(torch.cat([p.means, p.means + 100.0], 2), torch.cat([p.covs, p.covs], 2),
                          torch.tensor([[[0.01, 0.99]]], dtype=torch.float64), p.mask)
    assert bool(check_plans(into, two, CFG, 5.0, 0.1).ok)


def _overlaps(states, pred, cfg):
    """Exact box overlap of plans (B, T+1, 4) with every guarded moving mode."""
    bodies = agent_bodies(pred.means, cfg, 0.1)
    e = states[:, None, None, 1:]
    hit = boxes_overlap(e[..., :2], e[..., 2], pred.means, bodies.heading, cfg.length, cfg.width)
    hit = hit & ~follower_entries(states[:, 1:], bodies, cfg, 0.1)  # followers past their response time
    return (hit & bodies.known & guarded_modes(pred.probs, pred.mask, cfg.prob_floor)[..., None]).flatten(1).any(1)


@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_chosen_plans_never_overlap_a_guarded_mode(name):
    """Property: over random scenes the returned plan either passes the exact check
    or is the braking fallback, flagged."""
    cfg = PlannerConfig(name=name, iterations=15, guesses=("coast", "brake"))
    planner = Planner(cfg)
    flagged = 0
    for seed in range(4):
        s = random_scene(16, dtype=torch.float64, seed=seed)
        r = planner.plan(s.ego, s.reference, s.prediction, s.belief, s.agents)
        d = r.diagnostics
        hit = _overlaps(r.states, s.prediction, cfg.safety)
        assert not (hit & ~d.safety_intervened).any()
        assert (d.safety_ok | d.safety_intervened).all()
        u = r.controls[d.safety_intervened]
        assert (u[..., 0] >= cfg.accel_bounds[0] - 1e-9).all() and (u[..., 1] == 0).all()
        flagged += int(d.safety_intervened.sum())
    assert flagged < 64 * 0.25  # the layer reshapes plans; it rarely has to take over


def test_batched_equals_one_scene_at_a_time():
    cfg = PlannerConfig(name="no_probing", iterations=10, guesses=("coast", "brake"))
    planner = Planner(cfg)
    s = random_scene(4, dtype=torch.float64, seed=7)
    r = planner.plan(s.ego, s.reference, s.prediction, s.belief, s.agents)
    for b in range(4):
        one = planner.plan(EgoState(s.ego.state[b:b + 1]), s.reference[b:b + 1], GaussianMixture(s.prediction.means[b:b + 1],
                                                                  s.prediction.covs[b:b + 1],
                                                                  s.prediction.probs[b:b + 1],
                                                                  s.prediction.mask[b:b + 1]))
        assert torch.allclose(one.controls[0], r.controls[b], atol=1e-8)
        assert bool(one.diagnostics.safety_intervened[0]) == bool(r.diagnostics.safety_intervened[b])
        assert int(one.diagnostics.safety_rejected[0]) == int(r.diagnostics.safety_rejected[b])


def test_every_row_is_checked_and_a_candidate_whose_rows_all_fail_is_never_chosen():
    from torchprobe.synthetic import straight_reference

    # a car standing 22 m ahead; a footprint term too weak to shape the solve: the
    # candidate that drives on at 8 m/s fails the check in every guess, the one that stops does not
    s = lane_scene([(22.0, 0.0, 0.0)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0))
    ref = torch.stack([straight_reference(s.ego.state, 25, 0.1, v, 0.0) for v in (8.0, 0.0)], 1)
    cfg = PlannerConfig(name="no_probing", iterations=10, safety=SafetyConfig(weight=1e-6))
    d = Planner(cfg).plan(s.ego, ref, s.prediction).diagnostics
    G = len(cfg.guesses)
    assert math.isinf(float(d.candidate_scores[0, 0])) and math.isfinite(float(d.candidate_scores[0, 1]))
    assert int(d.chosen[0]) // G == 1 and G <= int(d.safety_rejected[0]) < 2 * G
    assert bool(d.safety_ok[0]) and not bool(d.safety_intervened[0])


def test_fallback_brakes_within_the_bounds_and_layer_off_changes_nothing_else():
    # a car predicted to drive into the ego from behind: no plan passes, the fallback brakes at most at the bound
    s = lane_scene([(-6.0, 0.0, 25.0)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 5.0))
    cfg = PlannerConfig(name="no_probing", iterations=5, fallback_decel=50.0)
    r = Planner(cfg).plan(s.ego, s.reference, s.prediction)
    assert bool(r.diagnostics.safety_intervened[0]) and not bool(r.diagnostics.safety_ok[0])
    assert float(r.controls[..., 0].min()) >= cfg.accel_bounds[0]
    off = dataclasses.replace(cfg, safety=SafetyConfig(enabled=False))
    r = Planner(off).plan(s.ego, s.reference, s.prediction)
    assert not bool(r.diagnostics.safety_intervened[0]) and bool(r.diagnostics.safety_ok[0])


# (follower x, follower speed) -> the escape: the ego at 8 m/s, 3 m of bumper gap to a
# follower guarded for 1 s. Worked out by hand with the Euler steps over that second:
# braking at 3 covers 6.65 m, holding 8 m, the bound 5.75 m, +3 m/s² 9.35 m.
ESCAPES = [
    ((-8.0, 12.0), 3.0),   # only clearing ahead leaves the follower room (12 - 9.35 < 3)
    ((-8.0, 10.0), 0.0),   # holding the speed does (10 - 8 < 3); braking at 3 does not (10 - 6.65 > 3)
    ((-40.0, 8.0), -3.0),  # far behind: the gentle braking, first in the order
]


@pytest.mark.parametrize("follower, want", ESCAPES)
def test_escape_takes_the_first_fallback_that_passes(follower, want):
    x, v = follower
    s = lane_scene([(x, 0.0, v)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0))
    esc = escape_plan(s.ego.state, s.prediction, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1)
    assert float(esc.accel[0]) == want and bool(esc.ok[0])
    assert torch.allclose(esc.controls[0, :, 0], torch.full((25,), want, dtype=torch.float64))
    assert not _overlaps(esc.states, s.prediction, CFG)[0]
    # the check fails each fallback before it in the order
    for a in fallback_accels(3.0, 5.0, 3.0)[:fallback_accels(3.0, 5.0, 3.0).index(want)]:
        assert not bool(check_plans(constant_plan(s.ego.state, 25, 0.1, a)[1], s.prediction, CFG, 5.0, 0.1).ok[0])


def test_steered_yaw_turns_the_heading_as_the_rollout_does():
    # within the yaw bound the heading error decays as (1 - dt / tau)^t: checked on the rollout
    T, dt = 25, 0.1
    heading, target = torch.tensor([0.2, -0.1], dtype=torch.float64), torch.tensor([0.0, 0.05], dtype=torch.float64)
    yaw = steered_yaw(heading, target, T, dt, (-0.5, 0.5))
    assert yaw.abs().max() < 0.5  # unclamped here
    x0 = torch.stack([torch.zeros(2), torch.zeros(2), heading, torch.full((2,), 6.0)], -1).double()
    _, states = constant_plan(x0, T, dt, 0.0, yaw)
    want = target[:, None] + (heading - target)[:, None] * (1 - dt / ESCAPE_TURN_TAU) ** torch.arange(T + 1)
    assert torch.allclose(states[..., 2], want.double(), atol=1e-12)
    # and the bound holds where the turn is steep
    assert steered_yaw(torch.tensor([1.0]), torch.tensor([0.0]), T, dt, (-0.5, 0.5)).min() == -0.5


def test_a_steered_escape_at_rest_does_not_turn():
    # a car cannot turn on the spot: with the turn speed, holding still steered keeps the
    # heading (the check then sees the body where it stays); moving off, it turns as the speed grows
    x0 = torch.tensor([[0.0, 0.0, 0.14, 0.0]], dtype=torch.float64)
    yaw = torch.full((1, 25), -0.5, dtype=torch.float64)
    u, states = constant_plan(x0, 25, 0.1, 0.0, yaw, turn_speed=2.8)
    assert torch.all(states[0, :, 2] == 0.14) and torch.all(u[..., 1] == 0)
    _, unicycle = constant_plan(x0, 25, 0.1, 0.0, yaw)
    assert float(unicycle[0, -1, 2]) < 0.14 - 1.0  # what the check saw without it
    u, states = constant_plan(x0, 25, 0.1, 2.0, yaw, turn_speed=2.8)
    assert float(u[0, 0, 1]) == 0.0 and float(u[0, 5, 1]) == pytest.approx(-0.5 * 1.0 / 2.8)


def test_escape_steers_out_of_a_half_finished_merge():
    # the ego halfway into the next lane (y = 2), heading 0.18 rad into it, between a follower
    # 5.5 m behind and a slower leader 7.5 m ahead (lane-change Monte Carlo seed 173): every
    # straight escape keeps driving into the lane and fails the check; turning back passes
    s = lane_scene([(-5.5, 2.0, 6.1), (7.5, 2.0, 5.6)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.18, 6.7))
    accels = fallback_accels(3.0, 5.0, 3.0)
    for a in accels:
        assert not bool(check_plans(constant_plan(s.ego.state, 25, 0.1, a)[1], s.prediction, CFG, 5.0, 0.1).ok[0])
    assert not bool(escape_plan(s.ego.state, s.prediction, CFG, accels, 5.0, 0.1).ok[0])
    esc = escape_plan(s.ego.state, s.prediction, CFG, accels, 5.0, 0.1, road_heading=torch.zeros(1).double())
    assert bool(esc.ok[0]) and not _overlaps(esc.states, s.prediction, CFG)[0]
    assert float(esc.controls[0, 0, 1]) < 0 and float(esc.states[0, -1, 2]) <= 1e-9  # turned back to the road or past it
    assert bool(check_plans(esc.states, s.prediction, CFG, 5.0, 0.1).ok[0])


@pytest.mark.parametrize("follower, want", ESCAPES)
def test_a_road_heading_changes_no_straight_escape_that_passes(follower, want):
    x, v = follower
    s = lane_scene([(x, 0.0, v)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0))
    a = escape_plan(s.ego.state, s.prediction, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1)
    b = escape_plan(s.ego.state, s.prediction, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1,
                    road_heading=torch.full((1,), 0.3).double())
    assert torch.equal(a.controls, b.controls) and torch.equal(a.states, b.states) and float(b.accel[0]) == want


def test_escape_keeps_out_of_a_crossing_car_before_it_keeps_the_stop_distance():
    # ego at 8 m/s along +x; a car crossing at x = 9.5 (along +y, reaching the ego's lane at
    # about 1.4 s) and a car standing at x = 45. Braking (gently or hard) or holding leaves
    # the ego in the crossing car's path; clearing ahead at +3 m/s² passes just in front of
    # it (bodies apart, covers touching: every option's margin is 0) but ends the horizon at
    # 15.5 m/s, short of the 25.6 m RSS distance to the standing car (intersection seed 5017:
    # the braking bound, first among equal margins, stopped the ego in a crossing car's path)
    T, dt = 25, 0.1
    t = torch.arange(1, T + 1, dtype=torch.float64) * dt
    crossing = torch.stack([torch.full_like(t, 9.5), -14.0 + 8.0 * t], -1)
    standing = torch.tensor([45.0, 0.0], dtype=torch.float64).expand(T, 2)
    means = torch.stack([crossing, standing])[None, :, None]  # (1, 2, 1, T, 2)
    covs = 0.01 * torch.eye(2, dtype=torch.float64).expand(1, 2, 1, T, 2, 2)
    pred = GaussianMixture(means, covs.contiguous(), torch.ones(1, 2, 1, dtype=torch.float64),
                           torch.ones(1, 2, dtype=torch.bool))
    ego = torch.tensor([[0.0, 0.0, 0.0, 8.0]], dtype=torch.float64)
    accels = fallback_accels(3.0, 5.0, 3.0)
    checks = {a: check_plans(constant_plan(ego, T, dt, a)[1], pred, CFG, 5.0, dt) for a in accels}
    assert not any(bool(c.footprint_ok[0]) for a, c in checks.items() if a <= 0)
    assert bool(checks[3.0].footprint_ok[0]) and not bool(checks[3.0].terminal_ok[0])
    assert all(float(c.min_margin[0]) == 0.0 for c in checks.values())
    esc = escape_plan(ego, pred, CFG, accels, 5.0, dt)
    assert float(esc.accel[0]) == 3.0 and not bool(esc.ok[0])


def test_escape_without_a_passing_fallback_brakes_at_the_bound_and_batches():
    # a car standing 6 m ahead of an ego at 10 m/s: every fallback hits it, braking hardest least
    stand = lane_scene([(6.0, 0.0, 0.0)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 10.0))
    esc = escape_plan(stand.ego.state, stand.prediction, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1)
    assert not bool(esc.ok[0]) and float(esc.accel[0]) == -5.0
    # batched = one scene at a time, over the hand cases and this one
    scenes = [lane_scene([(x, 0.0, v)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0)) for (x, v), _ in ESCAPES]
    scenes.append(stand)
    state = torch.cat([sc.ego.state for sc in scenes])
    pred = GaussianMixture(*(torch.cat([getattr(sc.prediction, f) for sc in scenes])
                             for f in ("means", "covs", "probs", "mask")))
    both = escape_plan(state, pred, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1)
    for b, sc in enumerate(scenes):
        one = escape_plan(sc.ego.state, sc.prediction, CFG, fallback_accels(3.0, 5.0, 3.0), 5.0, 0.1)
        assert torch.equal(one.states[0], both.states[b]) and float(one.accel[0]) == float(both.accel[b])
        assert bool(one.ok[0]) == bool(both.ok[b])


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_footprint_matches_plain_torch_and_gradcheck(seed, backend):
    from torchprobe.config import ObjectiveConfig
    from torchprobe.costs.base import Evaluation
    from torchprobe.costs.footprint import FootprintTerm, footprint_cost
    from torchprobe.scene import prepare_scene

    s = random_scene(4, dtype=torch.float64, seed=seed)
    ps = prepare_scene(s.ego, s.reference, s.prediction, ObjectiveConfig(alpha3=0.0))
    g = torch.Generator().manual_seed(seed)
    u = (torch.randn(4, 25, 2, generator=g, dtype=torch.float64) * torch.tensor([2.0, 0.2], dtype=torch.float64))
    u.requires_grad_(True)
    term = FootprintTerm(1.0, CFG, 5.0, backend=backend)
    fused = term.value(Evaluation(ps, u))
    (g_fused,) = torch.autograd.grad(fused.sum(), u)
    ev = Evaluation(ps, u)
    bodies = agent_bodies(ps.prediction.means, CFG, 0.1)
    plain = footprint_cost(ev.states, bodies, guarded_modes(ps.prediction.probs, ps.mask, CFG.prob_floor).double(),
                           CFG, 5.0, 0.1)
    (g_plain,) = torch.autograd.grad(plain.sum(), u)
    assert (plain > 0).any()  # some rows come near an agent: the comparison covers the barrier
    assert torch.allclose(fused, plain, rtol=1e-10, atol=1e-10)
    assert torch.allclose(g_fused, g_plain, rtol=1e-8, atol=1e-8 * float(g_plain.abs().max()))
    # the analytic gradient against finite differences, on a scaled-down cost
    small = u.detach()[:1, :8].clone().requires_grad_(True)
    ps1 = prepare_scene(type(s.ego)(s.ego.state[:1]), s.reference[:1, :9],
                        GaussianMixture(*(x[:1] for x in (s.prediction.means[..., :8, :], s.prediction.covs[..., :8, :, :],
                                                          s.prediction.probs, s.prediction.mask))),
                        ObjectiveConfig(alpha3=0.0, horizon=8))
    assert torch.autograd.gradcheck(lambda x: 1e-4 * term.value(Evaluation(ps1, x)), (small,), atol=1e-5)


def test_config_checks():
    from torchprobe.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match="safety.prob_floor"):
        from_dict(PlannerConfig, {"safety": {"prob_floor": 1.5}})
    with pytest.raises(ConfigError, match="safety.circles"):
        from_dict(PlannerConfig, {"safety": {"circles": 0}})
    with pytest.raises(ConfigError, match="accel_bounds"):
        from_dict(PlannerConfig, {"accel_bounds": [0.5, 3.0]})
    with pytest.raises(ConfigError, match="did you mean 'clearance'"):
        from_dict(PlannerConfig, {"safety": {"clearence": 0.4}})
