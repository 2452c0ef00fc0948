"""Property-based tests (Hypothesis) of the public boundary: random shapes, dtypes,
batch sizes, extreme and non-finite values. Every input ends in a result that is
finite and valid, or in a ``ValueError`` naming a field. Fixed example budgets and
derandomised draws keep CI time bounded and reproducible."""
from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchprobe.belief import effective_sample_size, posterior_mean_cov, systematic_resample
from torchprobe.config import (BeliefConfig, ConfigError, ObjectiveConfig, PlannerConfig, SafetyConfig,
                               ChanceConfig)
from torchprobe.fuzz import DEFECTS, FIELD_MESSAGE, MUTATIONS, PLANNERS, draw_inputs, run_case
from torchprobe.planner import Planner
from torchprobe.types import ParticleBelief
from torchprobe.wasserstein import bures_sq, wasserstein2

BUDGET = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow])

_PLANNERS = {name: Planner(PlannerConfig(name=name, iterations=4)) for name in PLANNERS}

extreme = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 1e6, math.nan, math.inf, -math.inf]),
)


def field_named(e: ValueError) -> bool:
    return bool(FIELD_MESSAGE.match(str(e)))


# --------------------------------------------------------------------------- planner


@BUDGET
@given(seed=st.integers(0, 2 ** 32 - 1), mutation=st.sampled_from(sorted(MUTATIONS)),
       planner=st.sampled_from(PLANNERS))
def test_planner_plans_safely_or_names_the_field(seed, mutation, planner):
    rng = np.random.default_rng(seed)
    x = MUTATIONS[mutation](draw_inputs(rng), rng)
    outcome = run_case(x, _PLANNERS[planner])
    assert outcome not in DEFECTS, (mutation, outcome)


@pytest.mark.parametrize("mutation", ["nan_reference", "inf_reference", "nan_warm_start", "float64_means",
                                      "int_means", "particles_D2", "particles_D4", "agents_batch+1",
                                      "prediction_batch+1", "huge_means", "non_spd_cov", "asymmetric_cov",
                                      "probs_times_2", "all_weights_-inf", "mask_not_bool"])
def test_each_defect_is_rejected_naming_the_field(mutation):
    """The mutations that always make the input wrong are rejected on every planner
    (probing uses the belief; the others must still refuse a wrong one)."""
    for seed in range(6):
        rng = np.random.default_rng(seed)
        x = draw_inputs(rng)
        if x.means.shape[1] == 0 or (mutation == "nan_warm_start" and x.warm_start is None):
            continue
        if mutation.startswith("float64_") and x.ego.dtype == torch.float64:
            continue
        # every agent real: a defect in a padding slot is allowed (padding is ignored)
        x = MUTATIONS[mutation](dataclasses.replace(x, mask=torch.ones_like(x.mask)), rng)
        for name, planner in _PLANNERS.items():
            assert run_case(x, planner) == "rejected", (mutation, name, seed)


def test_a_nan_in_a_later_reference_candidate_is_named():
    rng = np.random.default_rng(3)
    x = draw_inputs(rng)
    while x.reference.shape[1] < 2:
        x = draw_inputs(rng)
    ref = x.reference.clone()
    ref[0, -1, 1, 0] = math.nan
    with pytest.raises(ValueError, match=r"^reference: .*non-finite"):
        _PLANNERS["probing"].plan(*_args(dataclasses.replace(x, reference=ref)))


def _args(x):
    from torchprobe.types import AgentReference, EgoState, GaussianMixture

    return (EgoState(x.ego), x.reference, GaussianMixture(x.means, x.covs, x.probs, x.mask),
            ParticleBelief(x.particles, x.log_weights), AgentReference(x.agent_speed, x.agent_path))


# --------------------------------------------------------------------------- kernels


matrix = st.lists(extreme, min_size=4, max_size=4).map(lambda v: torch.tensor(v, dtype=torch.float64).view(2, 2))
spd = st.tuples(st.floats(0.01, 100), st.floats(0.01, 100), st.floats(-0.99, 0.99)).map(
    lambda t: torch.tensor([[t[0] ** 2, t[2] * t[0] * t[1]], [t[2] * t[0] * t[1], t[1] ** 2]], dtype=torch.float64))


@BUDGET
@given(c1=st.one_of(matrix, spd), c2=st.one_of(matrix, spd),
       m=st.lists(st.one_of(extreme, st.floats(-100, 100)), min_size=2, max_size=2))
def test_wasserstein_is_finite_or_names_the_field(c1, c2, m):
    mean = torch.tensor(m, dtype=torch.float64)
    try:
        w = wasserstein2(mean, c1, torch.zeros(2, dtype=torch.float64), c2)
    except ValueError as e:
        assert field_named(e), str(e)
        return
    assert math.isfinite(float(w)) and float(w) >= 0
    b = bures_sq(c1, c2)
    assert math.isfinite(float(b)) and float(b) >= 0


@BUDGET
@given(lw=st.lists(st.one_of(extreme, st.floats(-50, 0)), min_size=1, max_size=6),
       normalise=st.booleans(), d=st.integers(1, 4))
def test_belief_kernels_are_valid_or_name_the_field(lw, normalise, d):
    log_w = torch.tensor(lw, dtype=torch.float64).view(1, 1, -1)
    if normalise and bool(torch.isfinite(torch.logsumexp(log_w, -1)).all()):
        log_w = log_w - torch.logsumexp(log_w, -1, keepdim=True)
    M = log_w.shape[-1]
    b = ParticleBelief(torch.rand(1, 1, M, d, dtype=torch.float64, generator=torch.Generator().manual_seed(M)), log_w)
    for f in (effective_sample_size, posterior_mean_cov, lambda bb: systematic_resample(bb, threshold=2.0)[0]):
        try:
            out = f(b)
        except ValueError as e:
            assert field_named(e), str(e)
            continue
        tensors = out if isinstance(out, tuple) else (out,)
        for t in tensors:
            t = t.log_weights if isinstance(t, ParticleBelief) else t
            assert bool(torch.isfinite(t).all())


# --------------------------------------------------------------------------- configs


def _fields(cls):
    return [f.name for f in dataclasses.fields(cls)
            if typing.get_type_hints(cls)[f.name] in (int, float)]


@BUDGET
@given(data=st.data(), cls=st.sampled_from([PlannerConfig, ObjectiveConfig, BeliefConfig, SafetyConfig,
                                            ChanceConfig]))
def test_configs_built_in_python_check_themselves(data, cls):
    name = data.draw(st.sampled_from(_fields(cls)))
    value = data.draw(st.one_of(extreme, st.integers(-10 ** 6, 10 ** 6), st.text(max_size=3), st.none(),
                                st.booleans()))
    try:
        cfg = cls(**{name: value})
    except ConfigError as e:
        assert str(e).startswith(f"{cls.__name__}.{name}"), str(e)
        return
    v = getattr(cfg, name)
    assert isinstance(v, (int, float)) and not isinstance(v, bool)
    assert math.isfinite(v)


@pytest.mark.parametrize("kwargs, field", [
    (dict(name="probnig"), "name"), (dict(iterations=-1), "iterations"), (dict(lr=-1.0), "lr"),
    (dict(lr=math.inf), "lr"), (dict(fallback_decel=math.inf), "fallback_decel"), (dict(guesses=()), "guesses"),
    (dict(guesses=("wram",)), "guesses"),
])
def test_reproduced_planner_configs_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=rf"^PlannerConfig\.{field}"):
        PlannerConfig(**kwargs)


def test_did_you_mean_on_a_misspelt_name():
    with pytest.raises(ConfigError, match="did you mean 'probing'"):
        PlannerConfig(name="probnig")
