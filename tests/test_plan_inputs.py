"""The planner's one-pass native input check (torchprobe/native/inputs.cpp) against the
Python checks it stands in for (torchprobe/planner/inputs.py): on the fuzzer's valid
scenes and every one of its defects, it never passes what the Python checks reject, and
it passes what they accept unless the input sits at one of their tolerances."""
from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
import torch

from torchprobe import native
from torchprobe.fuzz import MUTATIONS, draw_inputs
from torchprobe.planner.inputs import check_plan_inputs
from torchprobe.types import AgentReference, EgoState, GaussianMixture, ParticleBelief

pytestmark = pytest.mark.skipif(native.load() is None, reason="native kernels unavailable")


def _args(x):
    return (EgoState(x.ego), x.reference, GaussianMixture(x.means, x.covs, x.probs, x.mask),
            ParticleBelief(x.particles, x.log_weights), AgentReference(x.agent_speed, x.agent_path), x.warm_start,
            x.candidate_cost)


def _python_accepts(args, **kw) -> bool:
    try:
        check_plan_inputs(*args, **kw)
    except ValueError:
        return False
    return True


def _native_accepts(args, **kw) -> bool:
    """Whether the native pass alone lets the inputs through: the Python checks after
    it are made to fail, so any input it does not pass raises."""
    import torchprobe.planner.inputs as mod

    real = mod._expect

    def slow_path(*a, **k):
        raise ValueError("slow path")

    mod._expect = slow_path
    try:
        check_plan_inputs(*args, native=True, **kw)
        return True
    except ValueError:
        return False
    finally:
        mod._expect = real


@pytest.mark.parametrize("mutation", list(MUTATIONS))
def test_native_check_agrees_with_the_python_checks(mutation):
    rng = np.random.default_rng(zlib.crc32(mutation.encode()))  # the same cases every run
    for _ in range(12):
        x = MUTATIONS[mutation](draw_inputs(rng), rng)
        args = _args(x)
        py = _python_accepts(args)
        nat = _native_accepts(args)
        assert not (nat and not py), f"{mutation}: the native pass accepted what the checks reject"
        if py and mutation != "none":
            continue  # a defect the checks tolerate (in padding, or within range): either answer is safe
        assert nat == py, mutation


def test_valid_inputs_take_the_native_pass_and_borderline_ones_the_checks():
    rng = np.random.default_rng(0)
    x = draw_inputs(rng)
    while x.means.shape[1] == 0 or not bool(x.mask.any()):
        x = draw_inputs(rng)
    assert _native_accepts(_args(x))
    # probabilities off by 0.7 of the tolerance: accepted by the checks, left to them by the native pass
    probs = x.probs.clone()
    b, n = [int(i) for i in x.mask.nonzero()[0]]
    probs[b, n, 0] += 0.7e-4
    args = _args(x.__class__(**{**x.__dict__, "probs": probs}))
    assert _python_accepts(args) and not _native_accepts(args)
    # a log-weight row normalised to within 0.7 of the tolerance: the same
    lw = x.log_weights.clone()
    lw[0, 0] += 0.7e-4
    args = _args(x.__class__(**{**x.__dict__, "log_weights": lw}))
    assert _python_accepts(args) and not _native_accepts(args)


def test_candidate_probs_and_padding():
    rng = np.random.default_rng(3)
    x = draw_inputs(rng)
    while x.means.shape[1] == 0 or not bool(x.mask.any()) or bool(x.mask.all()):
        x = draw_inputs(rng)
    B, N, K = x.probs.shape
    C = x.reference.shape[1]
    cp = x.probs[:, None].expand(B, C, N, K).clone()
    assert _native_accepts(_args(x), candidate_probs=cp)
    pad = (~x.mask).nonzero()[0]
    cp[pad[0], 0, pad[1]] = math.nan  # a padding agent's row is not read
    assert _native_accepts(_args(x), candidate_probs=cp) and _python_accepts(_args(x), candidate_probs=cp)
    real = x.mask.nonzero()[0]
    cp[real[0], 0, real[1], 0] += 0.5  # a real agent's row no longer sums to 1
    assert not _native_accepts(_args(x), candidate_probs=cp) and not _python_accepts(_args(x), candidate_probs=cp)
