"""Planner evidence on synthetic scenes (issue 3): tracking, barrier distance,
probing vs no probing, the risk cutoff, CC-MPC feasibility, batching, descent,
fallbacks and odd agent counts."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchprobe.barrier import mahalanobis, precision_2x2
from torchprobe.config import InfoConfig, ObjectiveConfig, PlannerConfig, SafetyConfig, load_config
from torchprobe.objective import Objective
from torchprobe.planner import Planner, shift_controls
from torchprobe.scene import prepare_scene
from torchprobe.synthetic import lane_scene, random_scene
from torchprobe.types import GaussianMixture

KEEP_YIELD = [(0.0, 0.0, 0.5), (-2.5, 0.0, 0.5)]


def plan(cfg: PlannerConfig, s, **kw):
    return Planner(cfg).plan(s.ego, s.reference, s.prediction, s.belief, s.agents, **kw)


def info_of(controls, s, oc: ObjectiveConfig):
    """Σ_i Info^i of given controls under a probing objective (independent of the planner)."""
    ps = prepare_scene(s.ego, s.reference, s.prediction, dataclasses.replace(oc, alpha3=1.0), s.belief, s.agents)
    out = Objective.from_config(dataclasses.replace(oc, alpha3=1.0))(ps, controls)
    return out.evaluation.diagnostics["info_per_agent"].sum(-1)


def test_clear_road_tracks_reference():
    s = lane_scene([], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0), ref_speed=8.0, ref_lane=4.0)
    r = plan(PlannerConfig(name="probing", iterations=80), s)
    err = (r.states[0, 1:, :2] - s.reference[0, 1:, :2]).norm(dim=-1)
    assert err.max() < 0.6, err
    assert abs(r.states[0, -1, 3] - 8.0) < 0.5
    # starting slow, it speeds up to the reference speed
    slow = lane_scene([], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 5.0), ref_speed=8.0)
    v = plan(PlannerConfig(name="probing", iterations=80), slow).states[0, :, 3]
    assert v[-1] > 7.5 and (v[1:11] > v[:10]).all()
    assert r.states[0, -1, 1] > 3.0  # moved over into the target lane
    assert not r.diagnostics.fell_back.any()


def test_mode_ahead_keeps_barrier_distance():
    # an agent 10 m ahead in the ego's lane, slower; the reference drives into it
    s = lane_scene([(10.0, 0.0, 4.0)], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0), ref_speed=8.0)
    # the soft barrier alone: the safety layer, which would keep the bodies apart anyway, off
    cfg = PlannerConfig(name="no_probing", iterations=80, safety=SafetyConfig(enabled=False))
    r = plan(cfg, s)
    p = s.prediction
    maha = mahalanobis(r.states[0, 1:, :2] - p.means[0, 0, 0], precision_2x2(p.covs[0, 0, 0]))
    L = cfg.objective.barrier.L
    risk = r.diagnostics.risk[0, 0, 0]
    q = maha - L * risk
    # the soft barrier may be entered, but by less than L σ: the plan keeps a
    # Mahalanobis distance of at least L (r - 1) > 0 from the mode at every step
    assert q.min() > -L, q
    assert (maha > L * (risk - 1.0)).all()
    # without the barrier the same planner drives into the agent
    free = plan(dataclasses.replace(cfg, objective=dataclasses.replace(cfg.objective, alpha2=0.0)), s)
    gap_free = (free.states[0, 1:, 0] - p.means[0, 0, 0, :, 0]).abs().min()
    gap = (r.states[0, 1:, 0] - p.means[0, 0, 0, :, 0]).abs().min()
    assert gap_free < 1.0 and gap > gap_free + 3.0
    assert r.states[0, -1, 3] < 7.0  # it braked


def test_probing_gains_more_information_than_no_probing():
    # the agent alongside in the next lane, the ego's reference in its own lane: merging
    # towards the agent would reveal it (with the reference in the agent's lane both plans
    # move over and gain the same, saturated information, 1.094 nats)
    s = lane_scene([(0.0, 4.0, 8.0)], KEEP_YIELD, ref_lane=0.0)
    probing = PlannerConfig(name="probing", iterations=60)
    r_p = plan(probing, s)
    r_n = plan(dataclasses.replace(probing, name="no_probing"), s)
    oc = probing.objective
    i_p, i_n = info_of(r_p.controls, s, oc), info_of(r_n.controls, s, oc)
    assert (i_p > 1.15 * i_n).all(), (i_p, i_n)
    # and it gets the information by moving differently, not by accident
    assert (r_p.controls - r_n.controls).abs().max() > 0.05


def test_cutoff_makes_probing_equal_no_probing():
    s = lane_scene([(0.0, 4.0, 8.0)], KEEP_YIELD, ref_lane=4.0)
    # per-mode risk r/p_k = 1 + exp(-αW) > 1 + 1e-9 for any W below ~80 m: every mode is blocked
    oc = dataclasses.replace(ObjectiveConfig(), info=InfoConfig(tau=1.0 + 1e-9, tau_scale="per_mode"))
    cfg = PlannerConfig(name="probing", iterations=40, objective=oc)
    r_p = plan(cfg, s)
    r_n = plan(dataclasses.replace(cfg, name="no_probing"), s)
    assert torch.equal(r_p.controls, r_n.controls)
    assert torch.all(r_p.diagnostics.info_per_agent == 0)
    # the default τ does allow probing in this scene, so the test above is not vacuous
    r_d = plan(PlannerConfig(name="probing", iterations=40), s)
    assert r_d.diagnostics.info_per_agent.sum() > 0


def test_cc_mpc_satisfies_chance_constraints_when_feasible():
    # agents in the far lane: staying in lane 0 is feasible; the reference asks to drift toward them
    s = lane_scene([(-10.0, 8.0, 8.0), (10.0, 8.0, 8.0)], [(0.0, 0.0, 0.6), (1.0, 0.0, 0.4)],
                   ref_lane=2.0, batch_size=2)
    r = plan(PlannerConfig(name="cc_mpc", iterations=100), s)
    assert (r.diagnostics.constraint_violation < 0.05).all(), r.diagnostics.constraint_violation
    assert "chance" in r.diagnostics.terms
    assert "safety" not in r.diagnostics.terms and "information" not in r.diagnostics.terms


def test_cc_mpc_reports_violation_when_infeasible():
    # an agent predicted right on top of the ego's start: no plan can satisfy the constraint at t = 1
    s = lane_scene([(0.5, 0.0, 8.0)], [(0.0, 0.0, 1.0)])
    r = plan(PlannerConfig(name="cc_mpc", iterations=20), s)
    assert r.diagnostics.constraint_violation[0] > 0.5


@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_batch_equals_single_solves(name):
    s = random_scene(4, num_agents=3, num_particles=50, seed=3, dtype=torch.float64)
    cfg = PlannerConfig(name=name, iterations=15)
    batch = plan(cfg, s)
    for b in range(4):
        sl = slice(b, b + 1)
        single = Planner(cfg).plan(
            type(s.ego)(s.ego.state[sl]), s.reference[sl],
            GaussianMixture(s.prediction.means[sl], s.prediction.covs[sl], s.prediction.probs[sl], s.prediction.mask[sl]),
            type(s.belief)(s.belief.particles[sl], s.belief.log_weights[sl]),
            type(s.agents)(s.agents.speed[sl], s.agents.path[sl]))
        torch.testing.assert_close(batch.controls[sl], single.controls, rtol=1e-6, atol=1e-8)
        assert batch.diagnostics.chosen[b] == single.diagnostics.chosen[0]


def test_objective_decreases_on_every_scene():
    s = random_scene(8, num_agents=3, seed=11)
    r = plan(PlannerConfig(name="probing", iterations=30, guesses=("coast",)), s)
    h = r.diagnostics.history
    assert (h[-1] < h[0]).all(), (h[0], h[-1])
    assert (h[1:] <= h[:-1] + 1e-6).all()  # best-so-far never increases


def test_nan_in_one_scene_falls_back_only_there():
    s = random_scene(3, seed=5, dtype=torch.float64)
    means = s.prediction.means.clone()
    means[1, 0, 0, 5, 0] = float("nan")
    pred = dataclasses.replace(s.prediction, means=means)
    cfg = PlannerConfig(name="probing", iterations=10)
    with pytest.raises(ValueError, match="means"):
        Planner(cfg).plan(s.ego, s.reference, pred, s.belief, s.agents)
    r = Planner(cfg).plan(s.ego, s.reference, pred, s.belief, s.agents, validate=False)
    assert r.diagnostics.fell_back.tolist() == [False, True, False]
    assert torch.isfinite(r.controls).all() and torch.isfinite(r.states).all()
    assert (r.controls[1, :, 0] < 0).all() and (r.controls[1, :, 1] == 0).all()  # brakes straight
    assert (r.states[1, :, 3] >= 0).all()


def test_zero_masked_and_mixed_agent_counts():
    zero = lane_scene([], [(0.0, 0.0, 1.0)], ref_lane=4.0)
    assert torch.isfinite(plan(PlannerConfig(iterations=5), zero).controls).all()
    s = random_scene(3, num_agents=4, seed=2, dtype=torch.float64)
    mask = torch.tensor([[True, True, True, True], [True, False, False, False], [False, False, False, False]])
    covs = s.prediction.covs.clone()
    covs[~mask] = 0.0  # padding may hold garbage (here: singular covariances)
    pred = dataclasses.replace(s.prediction, covs=covs, mask=mask)
    for name in ("probing", "no_probing", "cc_mpc"):
        r = Planner(PlannerConfig(name=name, iterations=5)).plan(s.ego, s.reference, pred, s.belief, s.agents)
        assert torch.isfinite(r.controls).all() and not r.diagnostics.fell_back.any()
        assert (r.diagnostics.info_per_agent[~mask] == 0).all()
    # scene 2 has no real agent: same plan as a scene without agents at all
    r = Planner(PlannerConfig(name="no_probing", iterations=5)).plan(s.ego, s.reference, pred)
    alone = lane_scene([], [(0.0, 0.0, 1.0)])
    r_alone = Planner(PlannerConfig(name="no_probing", iterations=5)).plan(
        type(s.ego)(s.ego.state[2:]), s.reference[2:],
        GaussianMixture(*(t[:, :0] for t in (alone.prediction.means.expand(1, 0, 1, 25, 2),
                                              alone.prediction.covs.expand(1, 0, 1, 25, 2, 2),
                                              alone.prediction.probs.expand(1, 0, 1))),
                        torch.zeros(1, 0, dtype=torch.bool)))
    torch.testing.assert_close(r.controls[2:], r_alone.controls)


def test_invalid_inputs_rejected():
    s = random_scene(2, seed=0)
    p = Planner(PlannerConfig(iterations=2))
    bad_probs = dataclasses.replace(s.prediction, probs=s.prediction.probs * 2)
    with pytest.raises(ValueError, match="probs"):
        p.plan(s.ego, s.reference, bad_probs, s.belief, s.agents)
    with pytest.raises(ValueError, match="reference"):
        p.plan(s.ego, s.reference[:, :-1], s.prediction, s.belief, s.agents)
    with pytest.raises(ValueError, match="belief"):
        p.plan(s.ego, s.reference, s.prediction)  # probing needs a belief
    with pytest.raises(ValueError, match="warm_start"):
        p.plan(s.ego, s.reference, s.prediction, s.belief, s.agents, warm_start=torch.zeros(2, 3, 2))


def test_bounds_hold_and_warm_start_is_used():
    s = random_scene(2, seed=4)
    cfg = PlannerConfig(iterations=20)
    r = plan(cfg, s)
    u = r.controls
    assert (u[..., 0] >= cfg.accel_bounds[0]).all() and (u[..., 0] <= cfg.accel_bounds[1]).all()
    assert (u[..., 1] >= cfg.yaw_rate_bounds[0]).all() and (u[..., 1] <= cfg.yaw_rate_bounds[1]).all()
    assert (r.states[..., 3] >= 0).all()
    warm = shift_controls(u)
    assert torch.equal(warm[:, :-1], u[:, 1:]) and torch.equal(warm[:, -1], u[:, -1])
    # with only the warm guess and no iterations to speak of, the plan stays at the warm start
    # (as applied: where the plan slows below the turn speed, its yaw rate shrinks with the speed)
    from torchprobe.dynamics import applied_controls

    r2 = plan(dataclasses.replace(cfg, iterations=1, lr=1e-9, guesses=("warm",)), s, warm_start=warm)
    torch.testing.assert_close(r2.controls, applied_controls(warm, r2.states, cfg.objective.turn_speed),
                               atol=1e-3, rtol=0)


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_a_slow_ego_is_sent_the_yaw_rate_its_model_applied(backend):
    """Below the turn speed the plan's yaw rates are the commanded ones times v / v_turn:
    rolled out as a plain unicycle they give the plan's states, and none exceeds the bound
    scaled by the speed (a car at rest is sent no yaw)."""
    from torchprobe.dynamics import rollout
    from torchprobe.planner.native_solve import native_solve_applies
    from torchprobe.types import EgoState

    cfg = PlannerConfig(name="no_probing", iterations=15, backend=backend)
    if backend == "native" and not native_solve_applies(cfg, "cpu"):
        pytest.skip("native kernels unavailable")
    s = random_scene(3, seed=5)
    st = s.ego.state.clone()
    st[:, 2] = torch.tensor([0.3, -0.2, 0.25])  # heading off the road: the plan wants to turn
    st[:, 3] = torch.tensor([0.0, 1.0, 2.0])
    s = dataclasses.replace(s, ego=EgoState(st))
    r = plan(cfg, s)
    vt = cfg.objective.turn_speed
    torch.testing.assert_close(rollout(s.ego.state, r.controls, cfg.objective.dt), r.states, rtol=1e-5, atol=1e-5)
    bound = max(abs(b) for b in cfg.yaw_rate_bounds) * (r.states[:, :-1, 3] / vt).clamp(max=1.0)
    assert (r.controls[..., 1].abs() <= bound + 1e-6).all()
    assert float(r.controls[0, 0, 1]) == 0.0  # at rest
    assert float(r.controls[..., 1].abs().max()) > 0.01  # and it does turn once moving


def test_turn_speed_needs_yaw_bounds_around_zero():
    from torchprobe.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match="yaw_rate_bounds.*turn_speed"):
        from_dict(PlannerConfig, {"yaw_rate_bounds": [0.1, 0.5]})
    from_dict(PlannerConfig, {"yaw_rate_bounds": [0.1, 0.5], "objective": {"turn_speed": 0.0}})
    with pytest.raises(ConfigError, match="turn_speed"):
        from_dict(PlannerConfig, {"objective": {"turn_speed": -1.0}})


def test_candidate_references_in_one_batch():
    # merging in front of a fast agent is impossible, behind a slow one easy: two references
    s = lane_scene([(2.0, 4.0, 8.0)], [(0.0, 0.0, 1.0)], ref_lane=4.0)
    ahead = s.reference.clone()
    behind = s.reference.clone()
    behind[..., 0] = s.reference[..., 0] - torch.linspace(0, 10, 26, dtype=s.reference.dtype)
    behind[..., 3] = 4.0
    refs = torch.stack([ahead, behind], dim=1)  # (B, C, T+1, 4)
    r = Planner(PlannerConfig(name="no_probing", iterations=40)).plan(s.ego, refs, s.prediction)
    assert r.controls.shape == (1, 25, 2)
    assert 0 <= int(r.diagnostics.chosen[0]) < 2 * len(PlannerConfig().guesses)


def test_presets_load():
    for name in ("probing", "no_probing", "cc_mpc"):
        cfg = load_config(PlannerConfig, f"configs/planner_{name}.yaml")
        assert cfg.name == name
    t1 = load_config(PlannerConfig, "configs/table1.yaml")
    oc = t1.objective
    assert (oc.alpha1, oc.alpha2, oc.alpha3, oc.barrier.L, oc.barrier.beta, oc.info.tau) == (0.9, 0.9, 0.1, 4.0, 0.02, 5.0)
    assert math.isclose(oc.dt * oc.horizon, 2.5)


def test_compiled_step_agrees_with_eager():
    # torch.compile path (cfg.compile=True) against the eager reference, same seeds
    s = random_scene(2, num_agents=2, num_particles=30, seed=8)
    cfg = PlannerConfig(name="probing", iterations=6, guesses=("coast", "brake"))
    eager = plan(cfg, s)
    compiled = plan(dataclasses.replace(cfg, compile=True), s)
    torch.testing.assert_close(compiled.controls, eager.controls, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(compiled.diagnostics.total, eager.diagnostics.total, rtol=1e-4, atol=1e-4)


def test_candidate_cost_ranks_candidates():
    # two candidate references, the second one lane 4 m away: without a selection cost the
    # near one wins; a cost on it larger than the tracking difference makes the far one win
    s = lane_scene([], [(0.0, 0.0, 1.0)], ego=(0.0, 0.0, 0.0, 8.0), ref_speed=8.0, ref_lane=0.0)
    far = s.reference.clone()
    far[..., 1] += 4.0
    refs = torch.stack([s.reference, far], dim=1)
    cfg = PlannerConfig(name="no_probing", iterations=10, guesses=("coast",))
    free = Planner(cfg).plan(s.ego, refs, s.prediction)
    assert int(free.diagnostics.chosen[0]) == 0
    paid = Planner(cfg).plan(s.ego, refs, s.prediction, candidate_cost=torch.tensor([[1e6, 0.0]]))
    assert int(paid.diagnostics.chosen[0]) == 1
    # the scores are the returned plan's objective for the chosen candidate, plus its selection cost
    sc = paid.diagnostics.candidate_scores
    assert sc.shape == (1, 2) and int(sc.argmin(1)[0]) == 1
    assert float(sc[0, 1]) == pytest.approx(float(paid.diagnostics.total[0]), rel=1e-6)
    torch.testing.assert_close(paid.diagnostics.candidate_scores - free.diagnostics.candidate_scores,
                               torch.tensor([[1e6, 0.0]], dtype=sc.dtype))
    with pytest.raises(ValueError, match="candidate_cost"):
        Planner(cfg).plan(s.ego, refs, s.prediction, candidate_cost=torch.zeros(1, 3))


def _two_candidates(s):
    far = s.reference.clone()
    far[..., 1] += 2.0
    return torch.stack([s.reference, far], dim=1)  # (B, C=2, T+1, 4)


@pytest.mark.parametrize("name", ["probing", "no_probing"])
def test_candidate_probs_equal_to_the_prediction_change_nothing(name):
    s = random_scene(2, num_agents=2, num_particles=20, seed=4)
    refs = _two_candidates(s)
    cfg = PlannerConfig(name=name, iterations=8, guesses=("warm", "coast"))
    same = s.prediction.probs[:, None].expand(2, 2, *s.prediction.probs.shape[1:]).contiguous()
    a = Planner(cfg).plan(s.ego, refs, s.prediction, s.belief, s.agents)
    b = Planner(cfg).plan(s.ego, refs, s.prediction, s.belief, s.agents, candidate_probs=same)
    torch.testing.assert_close(b.controls, a.controls, rtol=0, atol=0)
    torch.testing.assert_close(b.diagnostics.candidate_scores, a.diagnostics.candidate_scores, rtol=0, atol=0)


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_each_candidate_is_solved_with_its_own_probabilities(backend):
    # batch = loop: the candidates' scores with per-candidate p_k equal those of
    # separate one-candidate plans, each given that candidate's p_k as the prediction's
    s = random_scene(2, num_agents=2, num_particles=20, seed=5)
    refs = _two_candidates(s)
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(2, 2, 2, 3, generator=g, dtype=s.prediction.probs.dtype) + 0.05
    probs = probs / probs.sum(-1, keepdim=True)
    cfg = PlannerConfig(name="probing", iterations=8, guesses=("warm", "coast"), backend=backend)
    both = Planner(cfg).plan(s.ego, refs, s.prediction, s.belief, s.agents, candidate_probs=probs)
    for c in range(2):
        alone = Planner(cfg).plan(s.ego, refs[:, c], dataclasses.replace(s.prediction, probs=probs[:, c]), s.belief,
                                  s.agents)
        torch.testing.assert_close(both.diagnostics.candidate_scores[:, c], alone.diagnostics.candidate_scores[:, 0],
                                   rtol=1e-5, atol=1e-4)
    best = both.diagnostics.candidate_scores.argmin(1)
    assert torch.equal(both.diagnostics.chosen // 2, best)


def test_candidate_probs_are_checked():
    s = random_scene(1, num_agents=2, num_particles=20, seed=6)
    refs = _two_candidates(s)
    planner = Planner(PlannerConfig(name="no_probing", iterations=2))
    good = s.prediction.probs[:, None].expand(1, 2, 2, 3).contiguous()
    for bad, what in [(good[:, :1], "shape"), (good * 2, "sums to"), (good.clone().fill_(float("nan")), "NaN"),
                      (good - 0.5, "negative")]:
        with pytest.raises(ValueError, match=f"^candidate_probs: .*{what}"):
            planner.plan(s.ego, refs, s.prediction, candidate_probs=bad)
