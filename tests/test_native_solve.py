"""The whole Adam solve in one native call (torchprobe/native/solve.cpp) against the
autograd solve it replaces (Planner._solve, the terms of torchprobe/costs): the
objective and its gradient at random points, against autograd and against central
differences; whole solves on random scenes under every option the kernel reads;
batch = one scene at a time; a row with NaN; what keeps the torch solve."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import torchprobe.planner.adam as adam
from torchprobe.config import PlannerConfig, from_dict
from torchprobe.planner import Planner
from torchprobe.planner.native_solve import native_objective, native_solve_applies
from torchprobe.planner.squash import squash
from torchprobe.scene import prepare_scene, repeat_scene, with_reference
from torchprobe.synthetic import lane_scene, random_scene
from torchprobe.types import EgoState, GaussianMixture

VARIANTS = {
    "default": {},
    "reference frame": {"objective": {"utility": {"frame": "reference"}}},
    "risk about the reference": {"objective": {"risk": {"about": "reference"}}},
    "raw cutoff": {"objective": {"info": {"tau_scale": "raw", "tau": 0.5}}},
    "layer off": {"safety": {"enabled": False}},
    "no utility": {"objective": {"alpha1": 0.0}},
    "no soft barrier": {"objective": {"alpha2": 0.0}},
    "other Adam rates": {"lr": 0.2, "betas": [0.7, 0.99]},
}


def _cfg(name, over, **kw):
    return from_dict(PlannerConfig, {"name": name, **over, **kw})


def _rows(cfg, s, per=2):
    """The planner's rows: each scene repeated ``per`` times, with references that differ."""
    oc = cfg.effective_objective()
    scene = prepare_scene(s.ego, s.reference, s.prediction, oc, s.belief if oc.alpha3 > 0 else None,
                          s.agents if oc.alpha3 > 0 else None)
    rows = repeat_scene(scene, per)
    ref = rows.reference.clone()
    ref[1::2, 1:, 1] += 1.5  # the second candidate one lane over
    return scene, with_reference(rows, ref)


def _bounds(cfg, dtype):
    return torch.tensor([cfg.accel_bounds, cfg.yaw_rate_bounds], dtype=dtype)


def _autograd(cfg, rows, z, bounds):
    obj = adam.build_objective(dataclasses.replace(cfg, backend="torch"))
    zz = z.clone().requires_grad_(True)
    f = obj(rows, squash(zz, bounds), {}).total
    (g,) = torch.autograd.grad(f.sum(), zz)
    return f.detach(), g


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_objective_and_gradient_equal_autograd(name, variant):
    cfg = _cfg(name, VARIANTS[variant])
    for seed in range(3):
        s = random_scene(4, num_agents=3, num_modes=3, horizon=25, num_particles=40, dtype=torch.float64, seed=seed)
        scene, rows = _rows(cfg, s)
        g = torch.Generator().manual_seed(seed)
        z = torch.randn(8, 25, 2, generator=g, dtype=torch.float64)
        bounds = _bounds(cfg, torch.float64)
        f_n, g_n = native_objective(cfg, scene, rows, z, bounds)
        f_a, g_a = _autograd(cfg, rows, z, bounds)
        assert torch.allclose(f_n, f_a, rtol=1e-12, atol=1e-10)
        assert torch.allclose(g_n, g_a, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_objective_and_gradient_equal_autograd_where_the_yaw_authority_binds(name):
    """Starts from 0 to 2.6 m/s (below the turn speed), standstills included: the applied
    yaw rate, its control cost and the speed's share of the heading's gradient."""
    cfg = _cfg(name, {})
    assert cfg.objective.turn_speed > 0
    for seed in range(2):
        s = random_scene(4, num_agents=3, num_modes=3, horizon=25, num_particles=40, dtype=torch.float64, seed=seed)
        st = s.ego.state.clone()
        st[:, 3] = torch.tensor([0.0, 0.8, 1.7, 2.6], dtype=torch.float64)
        s = dataclasses.replace(s, ego=EgoState(st))
        scene, rows = _rows(cfg, s)
        z = torch.randn(8, 25, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        bounds = _bounds(cfg, torch.float64)
        f_n, g_n = native_objective(cfg, scene, rows, z, bounds)
        f_a, g_a = _autograd(cfg, rows, z, bounds)
        assert torch.allclose(f_n, f_a, rtol=1e-12, atol=1e-10)
        assert torch.allclose(g_n, g_a, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("K, M", [(1, 16), (2, 7), (3, 32), (5, 1), (7, 40)])
def test_information_term_equals_autograd_for_any_modes_and_particles(K, M):
    """The particle KL's paths: modes 1 to 6 in blocks of particles (M padded to whole
    blocks with weightless particles), 7 in the general loops; a mode of probability 0
    (its Z_k underflows, nothing reads its KL) and a probed mode whose logits all lie
    far below the others' (its q must be formed in the log domain)."""
    cfg = _cfg("probing", {})
    s = random_scene(4, num_agents=2, num_modes=K, horizon=25, num_particles=M, dtype=torch.float64, seed=K)
    if K > 1:
        probs = s.prediction.probs.clone()
        probs[0, 0, 0] = 0.0
        probs[0, 0] /= probs[0, 0].sum()
        s = dataclasses.replace(s, prediction=dataclasses.replace(s.prediction, probs=probs))
    scene, rows = _rows(cfg, s)
    z = torch.randn(8, 25, 2, generator=torch.Generator().manual_seed(K), dtype=torch.float64)
    bounds = _bounds(cfg, torch.float64)
    obj = adam.build_objective(dataclasses.replace(cfg, backend="torch"))
    ev = obj(rows, squash(z, bounds), {}).evaluation
    if K > 1:
        assert not bool(ev.diagnostics["probe_allowed"][:2, 0, 0].any())  # probability 0: never probed
        # scene 1's first mode probed in its first row (rows 2, 3): its logits moved far down
        n, k = [int(i) for i in ev.diagnostics["probe_allowed"][2].nonzero()[0]]
        logits = scene.static_logits.clone()
        logits[1, n, k] -= 800.0
        S, Cbar, phi = scene.info_static
        S = S.clone()
        S[1, n, k] -= 800.0 * scene.log_weights[1, n].exp().sum()
        scene = dataclasses.replace(scene, static_logits=logits, info_static=(S, Cbar, phi))
        rows = dataclasses.replace(rows, static_logits=logits.repeat_interleave(2, 0),
                                   info_static=tuple(x.repeat_interleave(2, 0) for x in (S, Cbar, phi)))
    f_n, g_n = native_objective(cfg, scene, rows, z, bounds)
    f_a, g_a = _autograd(cfg, rows, z, bounds)
    if K > 1 and M > 1:  # one mode or one particle: nothing to learn, the term is 0
        assert float(obj(rows, squash(z, bounds), {}).terms["information"].abs().min()) > 1e-6
    assert torch.allclose(f_n, f_a, rtol=1e-12, atol=1e-10)
    assert torch.allclose(g_n, g_a, rtol=1e-9, atol=1e-9)


def test_gradient_equals_central_differences_with_every_term_active():
    # a car close ahead in the lane: the footprint and the RSS term cost something,
    # the soft barrier and the information term too
    s = lane_scene([(9.0, 0.3, 4.0), (14.0, 3.5, 6.0)], [(0.0, 0.0, 0.6), (-2.0, 0.0, 0.4)], ego=(0.0, 0.0, 0.0, 8.0))
    cfg = PlannerConfig(name="probing")
    scene, rows = _rows(cfg, s, per=1)
    z = 0.3 * torch.randn(1, 25, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    bounds = _bounds(cfg, torch.float64)
    f, g = native_objective(cfg, scene, rows, z, bounds)
    obj = adam.build_objective(cfg)
    terms = obj(rows, squash(z, bounds), {}).terms
    assert all(float(v.abs()) > 1e-6 for v in terms.values()), terms
    h = 1e-6
    for t, j in [(0, 0), (3, 1), (10, 0), (17, 1), (24, 0)]:
        e = torch.zeros_like(z)
        e[0, t, j] = h
        fd = (native_objective(cfg, scene, rows, z + e, bounds)[0] - native_objective(cfg, scene, rows, z - e, bounds)[0])
        assert abs(float(fd) / (2 * h) - float(g[0, t, j])) < 1e-5 * max(1.0, abs(float(g[0, t, j])))


def _plan_both(cfg, args, **kw):
    a = Planner(dataclasses.replace(cfg, backend="native")).plan(*args, **kw)
    b = Planner(dataclasses.replace(cfg, backend="torch")).plan(*args, **kw)
    return a, b


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_solve_equals_the_autograd_solve(name, variant):
    cfg = _cfg(name, VARIANTS[variant], iterations=25, guesses=["warm", "coast", "brake"])
    assert native_solve_applies(dataclasses.replace(cfg, backend="native"), "cpu")
    s = random_scene(5, num_agents=3, num_modes=3, horizon=25, num_particles=30, dtype=torch.float64, seed=11)
    ref = torch.stack([s.reference, s.reference + torch.tensor([0.0, 3.5, 0.0, 0.0], dtype=torch.float64)], 1)
    warm = 0.5 * torch.randn(5, 25, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a, b = _plan_both(cfg, (s.ego, ref, s.prediction, s.belief, s.agents), warm_start=warm)
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    da, db = a.diagnostics, b.diagnostics
    assert torch.equal(da.iterations, db.iterations) and torch.equal(da.chosen, db.chosen)
    assert torch.equal(da.converged, db.converged) and torch.equal(da.safety_intervened, db.safety_intervened)
    assert da.history.shape == db.history.shape
    assert torch.allclose(da.history, db.history, rtol=1e-10, atol=1e-8)
    # what the native solve keeps of the best iterate = the torch objective evaluated at it
    assert torch.allclose(a.states, b.states, rtol=0, atol=1e-9)
    assert torch.allclose(da.total, db.total, rtol=1e-10, atol=1e-8)
    assert da.terms.keys() == db.terms.keys()
    for name in db.terms:
        assert torch.allclose(da.terms[name], db.terms[name], rtol=1e-9, atol=1e-8), name
    assert torch.allclose(da.risk, db.risk, rtol=1e-9, atol=1e-12)
    assert torch.allclose(da.info_per_agent, db.info_per_agent, rtol=1e-9, atol=1e-10)
    assert torch.allclose(da.constraint_violation, db.constraint_violation, rtol=1e-9, atol=1e-10)
    assert torch.equal(da.safety_ok, db.safety_ok)


@pytest.mark.parametrize("circles", [1, 2])
def test_cc_mpc_with_binding_constraints_equals_the_autograd_solve(circles):
    # a slower car ahead in the ego's lane and one beside it: the chance constraints bind, the
    # multipliers grow every multiplier_every iterations and the best iterate restarts
    s = lane_scene([(10.0, 0.0, 3.0), (4.0, 3.5, 8.0)], [(0.0, 0.0, 0.7), (-1.0, -0.5, 0.3)],
                   ego=(0.0, 0.0, 0.0, 9.0), ref_speed=10.0, batch_size=2)
    s.ego.state[1, 1] = 0.6  # the second scene a little off the lane centre
    cfg = from_dict(PlannerConfig, {"name": "cc_mpc", "iterations": 30, "guesses": ["warm", "brake"],
                                    "chance": {"circles": circles}})
    a, b = _plan_both(cfg, (s.ego, s.reference, s.prediction))
    da, db = a.diagnostics, b.diagnostics
    assert bool((db.terms["chance"].abs() > 1e-6).all()), db.terms  # the augmented Lagrangian is at work
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    assert torch.equal(da.iterations, db.iterations) and torch.equal(da.converged, db.converged)
    assert torch.allclose(da.history, db.history, rtol=1e-10, atol=1e-8)
    for name in db.terms:
        assert torch.allclose(da.terms[name], db.terms[name], rtol=1e-9, atol=1e-8), name
    assert torch.allclose(da.constraint_violation, db.constraint_violation, rtol=1e-9, atol=1e-10)


def test_stalled_rows_stop_and_report_converged_as_the_autograd_solve():
    cfg = PlannerConfig(name="no_probing", iterations=60, tol=1e-2, patience=2)
    s = random_scene(6, num_agents=2, num_modes=2, horizon=25, num_particles=20, dtype=torch.float64, seed=3)
    a, b = _plan_both(cfg, (s.ego, s.reference, s.prediction))
    assert bool(a.diagnostics.converged.any()) and bool((a.diagnostics.iterations < 60).all())
    assert torch.equal(a.diagnostics.converged, b.diagnostics.converged)
    assert torch.equal(a.diagnostics.iterations, b.diagnostics.iterations)
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)


def test_float32_close_to_the_autograd_solve():
    cfg = PlannerConfig(name="probing", iterations=20)
    s = random_scene(4, num_agents=3, num_modes=3, horizon=25, num_particles=50, dtype=torch.float32, seed=2)
    a, b = _plan_both(cfg, (s.ego, s.reference, s.prediction, s.belief, s.agents))
    assert (a.controls - b.controls).abs().max() < 1e-2
    rel = (a.diagnostics.total - b.diagnostics.total).abs() / b.diagnostics.total.abs().clamp_min(1.0)
    assert float(rel.max()) < 1e-3


def test_batched_equals_one_scene_at_a_time():
    cfg = PlannerConfig(name="probing", iterations=15)
    s = random_scene(4, num_agents=3, num_modes=3, horizon=25, num_particles=30, dtype=torch.float64, seed=8)
    planner = Planner(dataclasses.replace(cfg, backend="native"))
    r = planner.plan(s.ego, s.reference, s.prediction, s.belief, s.agents)
    for b in range(4):
        p = s.prediction
        one = planner.plan(EgoState(s.ego.state[b:b + 1]), s.reference[b:b + 1],
                           GaussianMixture(p.means[b:b + 1], p.covs[b:b + 1], p.probs[b:b + 1], p.mask[b:b + 1]),
                           type(s.belief)(s.belief.particles[b:b + 1], s.belief.log_weights[b:b + 1]),
                           type(s.agents)(s.agents.speed[b:b + 1], s.agents.path[b:b + 1]))
        assert torch.allclose(one.controls[0], r.controls[b], rtol=0, atol=1e-12)


def test_a_row_with_nan_falls_back_as_with_the_autograd_solve():
    cfg = PlannerConfig(name="no_probing", iterations=10)
    s = random_scene(3, num_agents=2, num_modes=2, horizon=25, num_particles=20, dtype=torch.float64, seed=5)
    ref = s.reference.clone()
    ref[1, 5:, 0] = math.nan  # one scene's reference turns NaN: its rows never score finite
    a, b = _plan_both(cfg, (s.ego, ref, s.prediction), validate=False)
    assert bool(a.diagnostics.fell_back[1]) and not bool(a.diagnostics.fell_back[[0, 2]].any())
    assert torch.equal(a.diagnostics.fell_back, b.diagnostics.fell_back)
    assert torch.isfinite(a.controls).all()
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)


def test_what_keeps_the_torch_solve():
    assert not native_solve_applies(PlannerConfig(name="probing", backend="torch"), "cpu")
    assert not native_solve_applies(PlannerConfig(name="probing", compile=True), "cpu")
    assert not native_solve_applies(from_dict(PlannerConfig, {"objective": {"info": {"variant": "expected"}}}), "cpu")
    assert not native_solve_applies(PlannerConfig(name="probing"), "meta")


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.skipif(not torch.backends.openmp.is_available(), reason="torch without OpenMP: one thread")
def test_the_solve_runs_its_rows_on_torchs_threads(two_threads):
    # compiled without -fopenmp, ATen's parallel_for in the kernels runs on one thread, silently
    from torchprobe.native import load

    assert load().parallel_threads(64) == 2
    assert load().parallel_threads(1) == 1


def test_two_threads_plan_as_one_bit_for_bit(two_threads):
    cfg = PlannerConfig(name="probing", iterations=12, backend="native")
    s = random_scene(6, num_agents=3, num_modes=3, horizon=25, num_particles=40, dtype=torch.float32, seed=4)
    args = (s.ego, s.reference, s.prediction, s.belief, s.agents)
    two = Planner(cfg).plan(*args)
    torch.set_num_threads(1)
    one = Planner(cfg).plan(*args)
    assert torch.equal(two.controls, one.controls) and torch.equal(two.diagnostics.total, one.diagnostics.total)
