"""The native kernels (torchprobe/native): the same solves as the torch kernels they
replace (which tests/safety/test_layer.py checks against plain autograd), the
backend switch, and the torch fallback where they cannot be built."""
from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import textwrap

import pytest
import torch

import torchprobe.native as native
from torchprobe.config import ConfigError, PlannerConfig, from_dict
from torchprobe.planner import Planner
from torchprobe.synthetic import random_scene


@pytest.mark.parametrize("name", ["probing", "no_probing", "cc_mpc"])
def test_native_solve_equals_torch_solve(name):
    cfg = PlannerConfig(name=name, iterations=20)
    s = random_scene(6, num_agents=3, num_modes=3, horizon=25, num_particles=30, dtype=torch.float64, seed=4)
    args = (s.ego, s.reference, s.prediction, s.belief, s.agents)
    a = Planner(dataclasses.replace(cfg, backend="native")).plan(*args)
    b = Planner(dataclasses.replace(cfg, backend="torch")).plan(*args)
    assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    # the footprint term shaped these solves (batch = one scene at a time: tests/test_planner.py, native by default)
    off = Planner(dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, enabled=False))).plan(*args)
    assert (a.controls - off.controls).abs().max() > 1e-3
    assert torch.equal(a.diagnostics.safety_intervened, b.diagnostics.safety_intervened)
    assert torch.allclose(a.diagnostics.safety_margin, b.diagnostics.safety_margin, rtol=0, atol=1e-9)


def test_backend_resolution():
    assert native.resolve("torch", "cpu") is False
    assert native.resolve("native", "cpu") is True  # this machine has a compiler
    assert native.resolve("auto", "cpu") is True
    assert native.resolve("auto", "meta") is False  # not on the CPU: the torch kernels
    with pytest.raises(native.NativeBuildError, match="CPU only"):
        native.resolve("native", "meta")
    with pytest.raises(ConfigError, match="backend"):
        from_dict(PlannerConfig, {"backend": "cuda"})


def test_auto_warns_once_and_falls_back_where_the_build_failed(monkeypatch):
    monkeypatch.setattr(native, "_module", None)
    monkeypatch.setattr(native, "_error", "RuntimeError: no compiler")
    monkeypatch.setattr(native, "_warned", False)
    with pytest.warns(RuntimeWarning, match="no compiler"):
        assert native.resolve("auto", "cpu") is False
    assert native.resolve("auto", "cpu") is False  # the second time silently
    with pytest.raises(native.NativeBuildError, match="no compiler"):
        native.resolve("native", "cpu")


@pytest.mark.slow
def test_without_a_compiler_planning_runs_on_the_torch_kernels(tmp_path):
    # a fresh extension cache and no compiler: the build fails, the plan is the torch one
    code = textwrap.dedent("""
        import warnings, torch
        from torchprobe.config import PlannerConfig
        from torchprobe.planner import Planner
        from torchprobe.synthetic import random_scene
        import torchprobe.native as native
        s = random_scene(2, dtype=torch.float64, seed=1)
        args = (s.ego, s.reference, s.prediction, s.belief, s.agents)
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            a = Planner(PlannerConfig(iterations=10)).plan(*args)
        assert native.build_error() is not None, "the build should have failed"
        assert any("native kernels unavailable" in str(x.message) for x in w), [str(x.message) for x in w]
        b = Planner(PlannerConfig(iterations=10, backend="torch")).plan(*args)
        assert torch.equal(a.controls, b.controls)
        print("ok")
    """)
    env = dict(os.environ, TORCH_EXTENSIONS_DIR=str(tmp_path / "ext"), CXX=str(tmp_path / "no-such-compiler"),
               PATH=str(tmp_path))  # nor ninja, nor g++ on PATH
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_the_build_matches_the_cpu(monkeypatch):
    suffix, flags = native.isa_flags()
    wide = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")
    assert (suffix, flags) == (("_avx2", ["-mavx2", "-mfma"]) if wide else ("", []))
    monkeypatch.setenv("TORCHPROBE_NATIVE_ISA", "baseline")
    assert native.isa_flags() == ("", [])


@pytest.mark.slow
def test_the_baseline_build_runs_the_same_solves():
    # what a CPU without AVX2 builds and runs: the native solves equal the torch ones there too
    code = textwrap.dedent("""
        import dataclasses, torch
        import torchprobe.native as native
        from torchprobe.config import PlannerConfig
        from torchprobe.planner import Planner
        from torchprobe.synthetic import random_scene
        assert native.isa_flags() == ("", [])
        s = random_scene(4, num_particles=30, dtype=torch.float64, seed=4)
        args = (s.ego, s.reference, s.prediction, s.belief, s.agents)
        for name in ("probing", "no_probing"):
            cfg = PlannerConfig(name=name, iterations=20)
            a = Planner(dataclasses.replace(cfg, backend="native")).plan(*args)
            b = Planner(dataclasses.replace(cfg, backend="torch")).plan(*args)
            assert torch.allclose(a.controls, b.controls, rtol=0, atol=1e-9), name
        print("ok")
    """)
    env = dict(os.environ, TORCHPROBE_NATIVE_ISA="baseline")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def _plans_near_agents(means: torch.Tensor, seed: int) -> torch.Tensor:
    """Ego plans (B, T+1, 4) that wander among the agents' mode paths, so that some
    steps overlap a body, some come near one and some are clear."""
    B, N, K, T, _ = means.shape
    g = torch.Generator().manual_seed(seed)
    pick = means[torch.arange(B), torch.randint(N, (B,), generator=g), torch.randint(K, (B,), generator=g)]  # (B, T, 2)
    pos = pick + torch.randn(B, 1, 2, generator=g, dtype=means.dtype) * 6.0 \
        + torch.randn(B, T, 2, generator=g, dtype=means.dtype).cumsum(1) * 0.3
    head = torch.rand(B, T, 1, generator=g, dtype=means.dtype) * 6.3 - 3.15
    speed = torch.rand(B, T, 1, generator=g, dtype=means.dtype) * 12.0
    states = torch.cat([pos, head, speed], -1)
    return torch.cat([states[:, :1], states], 1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_native_check_equals_the_torch_check(seed):
    from torchprobe.config import SafetyConfig
    from torchprobe.safety.layer import agent_bodies, check_plans
    from torchprobe.synthetic import lane_scene

    assert native.resolve("native")
    scenes = [random_scene(16, num_agents=3, num_modes=3, horizon=25, dtype=torch.float64, seed=seed)]
    # a standing car (heading unknown: the disc), a follower closing up, nobody at all
    scenes.append(lane_scene([(15.0, 0.0, 0.0), (-8.0, 0.0, 9.0)], [(0.0, 0.0, 0.7), (1.5, 0.0, 0.3)], batch_size=16))
    scenes.append(lane_scene([], [(0.0, 0.0, 1.0)], batch_size=4))
    seen = set()
    for cfg in (SafetyConfig(), SafetyConfig(circles=2, check_margin=0.3, follower_response=0.55),
                SafetyConfig(terminal=False, prob_floor=0.3)):
        for s in scenes:
            p = s.prediction
            states = _plans_near_agents(p.means, seed) if p.means.shape[1] else s.reference
            bodies = agent_bodies(p.means, cfg, 0.1)
            a = check_plans(states, p, cfg, 5.0, 0.1, bodies, native=True)
            b = check_plans(states, p, cfg, 5.0, 0.1, bodies, native=False)
            assert torch.equal(a.footprint_ok, b.footprint_ok) and torch.equal(a.terminal_ok, b.terminal_ok)
            assert torch.allclose(a.min_margin, b.min_margin, rtol=0, atol=1e-9)
            seen.update((name, bool(v)) for name, x in (("footprint", b.footprint_ok), ("terminal", b.terminal_ok))
                        for v in x)
    # the cases cover both outcomes of both parts
    assert seen == {("footprint", True), ("footprint", False), ("terminal", True), ("terminal", False)}


@pytest.mark.parametrize("per", [1, 3])
def test_a_check_of_several_plans_per_scene_equals_the_check_of_each_row(per):
    # the solve's rows read the scene-level bodies (per rows to a scene), natively and in torch
    from torchprobe.config import SafetyConfig
    from torchprobe.safety.layer import agent_bodies, check_bodies, guarded_modes

    assert native.resolve("native")
    cfg = SafetyConfig(circles=2, check_margin=0.3)
    s = random_scene(6, num_agents=3, num_modes=3, horizon=25, dtype=torch.float64, seed=11)
    p = s.prediction
    states = torch.cat([_plans_near_agents(p.means, seed) for seed in range(per)], 0)  # (per·B, T+1, 4), plan-major
    B = p.means.shape[0]
    states = states.view(per, B, *states.shape[1:]).transpose(0, 1).reshape(B * per, *states.shape[1:])  # scene-major
    bodies = agent_bodies(p.means, cfg, 0.1)
    guarded = guarded_modes(p.probs, p.mask, cfg.prob_floor)
    scene_of = torch.arange(B * per) // per
    want = check_bodies(states, bodies.rows(scene_of), guarded[scene_of], cfg, 5.0, 0.1)
    for use_native in (True, False):
        got = check_bodies(states, bodies, guarded, cfg, 5.0, 0.1, native=use_native, per=per)
        assert torch.equal(got.footprint_ok, want.footprint_ok) and torch.equal(got.terminal_ok, want.terminal_ok)
        assert torch.allclose(got.min_margin, want.min_margin, rtol=0, atol=1e-9)
    assert not want.footprint_ok.all() and want.footprint_ok.any()  # both outcomes among the rows
    with pytest.raises(RuntimeError, match="not 4 per scene"):
        check_bodies(states, bodies, guarded, cfg, 5.0, 0.1, native=True, per=4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_bodies_equal_the_torch_bodies(dtype):
    from torchprobe.config import SafetyConfig
    from torchprobe.safety.layer import agent_bodies

    assert native.resolve("native")
    g = torch.Generator().manual_seed(7)
    means = torch.cumsum(torch.randn(5, 4, 3, 25, 2, generator=g, dtype=torch.float64), dim=3)
    # standing stretches: at the start, in the middle, at the end, throughout (one mode,
    # then every mode of an agent: its heading unknown), and sub-threshold creeping
    means[0, 0, 0, :6] = means[0, 0, 0, 6]
    means[0, 0, 1, 8:14] = means[0, 0, 1, 8]
    means[0, 0, 2, 20:] = means[0, 0, 2, 20]
    means[1, 1, 0] = means[1, 1, 0, :1]
    means[2, 2] = means[2, 2, :, :1]
    means[3, 3, 1] = means[3, 3, 1, :1] + 0.005 * torch.arange(25, dtype=torch.float64)[:, None]
    means = means.to(dtype)
    tol = dict(rtol=0, atol=1e-5 if dtype == torch.float32 else 1e-12)
    for m in (means, means[:, :, :, :1], means[:, :0]):  # also one step, and no agents
        a, b = agent_bodies(m, SafetyConfig(), 0.1, native=True), agent_bodies(m, SafetyConfig(), 0.1)
        assert torch.equal(a.known, b.known)
        for name in ("tangent", "middle", "extra", "velocity", "at", "offsets"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape and torch.allclose(x, y, **tol), name
        # the same angle (atan2's branch cut may land on either side at -0.0)
        assert torch.allclose(torch.cos(a.heading - b.heading), torch.ones_like(a.heading), **tol)
    full = agent_bodies(means, SafetyConfig(), 0.1)
    # the cases cover all three outcomes: own heading, a sibling's, unknown
    assert not bool(full.known[2, 2].any()) and bool(full.known[1, 1].all()) and bool(full.known.all(-1).sum() > 50)


@pytest.mark.parametrize("dtype, ulps", [(torch.float32, 2), (torch.float64, 2)])
def test_fast_exp_and_log_within_ulps_of_the_library(dtype, ulps):
    # the kernels' vectorisable exp and log (native/rows.h) against torch's, over their range
    native.load()
    fi = torch.finfo(dtype)
    lo = -87.0 if dtype == torch.float32 else -708.0
    x = torch.cat([torch.linspace(lo, -lo, 200_001, dtype=torch.float64),
                   torch.tensor([0.0, 1e-30, -1e-30, 0.5, 1.0, 2.0])]).to(dtype)
    e = torch.ops.torchprobe.fast_exp_log(x)[0]
    ref = torch.exp(x.double())
    assert float(((e.double() - ref).abs() / (ref * fi.eps)).max()) <= ulps
    pos = torch.cat([torch.logspace(-37 if dtype == torch.float32 else -307, 37 if dtype == torch.float32 else 307,
                                    200_001, dtype=torch.float64), torch.tensor([1.0, 2.0, 0.999999, 1.000001])])
    lg = torch.ops.torchprobe.fast_exp_log(pos.to(dtype))[1]
    ref = torch.log(pos.to(dtype).double())
    # absolute in ulps of max(|log x|, 1): near x = 1 log x -> 0 and the bound is absolute there
    assert float(((lg.double() - ref).abs() / (ref.abs().clamp_min(1.0) * fi.eps)).max()) <= ulps
    special = torch.tensor([math.nan, math.inf, -math.inf, 0.0, -1.0, 1e4, -1e4], dtype=dtype)
    e, lg, _ = torch.ops.torchprobe.fast_exp_log(special)
    assert math.isnan(e[0]) and e[1] == math.inf and e[2] == 0 and e[3] == 1 and e[5] == math.inf and e[6] == 0
    assert math.isnan(lg[0]) and lg[1] == math.inf and lg[3] == -math.inf and math.isnan(lg[4])


@pytest.mark.parametrize("dtype, ulps", [(torch.float32, 3), (torch.float64, 3)])
def test_fast_tanh_within_ulps_of_the_library(dtype, ulps):
    # the distance cap's and the controls' tanh (native/rows.h): relative precision kept near 0,
    # across the switch from the polynomial to exp at |x| = 0.175, and saturated far out
    native.load()
    fi = torch.finfo(dtype)
    x = torch.cat([torch.linspace(-30.0, 30.0, 200_001, dtype=torch.float64),
                   torch.logspace(-30, 1, 20_001, dtype=torch.float64),
                   torch.linspace(0.17, 0.18, 10_001, dtype=torch.float64)]).to(dtype)
    x = torch.cat([x, -x])
    th = torch.ops.torchprobe.fast_exp_log(x)[2]
    ref = torch.tanh(x.double())
    assert float(((th.double() - ref).abs() / (ref.abs() * fi.eps)).max()) <= ulps
    special = torch.tensor([math.nan, math.inf, -math.inf, 0.0, 1e4, -1e4], dtype=dtype)
    th = torch.ops.torchprobe.fast_exp_log(special)[2]
    assert math.isnan(th[0]) and th[1] == 1 and th[2] == -1 and th[3] == 0 and th[4] == 1 and th[5] == -1


def test_a_build_lock_dies_with_its_holder_and_a_left_torch_lock_is_removed(tmp_path, monkeypatch):
    # torch's lock, left by a process killed while loading, made every later load wait forever
    import signal

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    from torch.utils import cpp_extension

    folder = cpp_extension._get_build_directory("tp_lock_test", verbose=False)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from torchprobe import native\n"
        "with native.build_lock('tp_lock_test'):\n"
        "    open(sys.argv[1], 'w').close(); print('held', flush=True); time.sleep(600)"),
        os.path.join(folder, "lock")], stdout=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(native.NativeBuildError, match="another process's build of tp_lock_test"):
            with native.build_lock("tp_lock_test", wait_s=0.3):
                pass
        assert os.path.exists(os.path.join(folder, "lock"))  # the live holder's lock is left alone
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.communicate(timeout=30)
    with pytest.warns(RuntimeWarning, match="killed during its build"):
        with native.build_lock("tp_lock_test", wait_s=5.0):
            assert not os.path.exists(os.path.join(folder, "lock"))
