"""Fuzz the planner's public boundary: random and extreme scenes, one defect each.

    python -m torchprobe.fuzz --cases 3000          # all three planners, report counts

Each case draws a random scene (batch, agents, modes, horizon, particles, dtype),
applies one :data:`MUTATIONS` entry (NaN or Inf in one field, a huge value, a
non-SPD covariance, mixed dtypes, a wrong shape, ...) and plans. The outcome is
one of:

- ``ok``: a plan came back with finite controls within the bounds, finite
  states and finite diagnostics (``fell_back`` / ``safety_intervened`` say where
  a fallback was used);
- ``rejected``: ``ValueError`` whose message starts with the field it names;
- anything else is a defect: ``nan_plan``, ``out_of_bounds``,
  ``nonfinite_diagnostics``, ``unnamed_error`` (a ValueError not naming a
  field) or ``crash`` (any other exception).

:func:`run_case` is what the property tests (tests/test_properties.py) call.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
from collections import Counter
from typing import Callable

import numpy as np
import torch

from .config import PlannerConfig
from .planner import Planner
from .synthetic import random_scene
from .types import AgentReference, EgoState, GaussianMixture, ParticleBelief

Tensor = torch.Tensor

#: A ValueError naming a field: ``name: ...``, ``a.b[2]: ...``.
FIELD_MESSAGE = re.compile(r"^[A-Za-z_][\w.\[\]]*: ")
DEFECTS = ("nan_plan", "out_of_bounds", "nonfinite_diagnostics", "unnamed_error", "crash")
PLANNERS = ("probing", "no_probing", "cc_mpc")


@dataclasses.dataclass
class Inputs:
    """Everything ``Planner.plan`` takes, as plain fields a mutation may replace."""

    ego: Tensor  # (B, 4)
    reference: Tensor  # (B, C, T+1, 4)
    means: Tensor  # (B, N, K, T, 2)
    covs: Tensor  # (B, N, K, T, 2, 2)
    probs: Tensor  # (B, N, K)
    mask: Tensor  # (B, N)
    particles: Tensor  # (B, N, M, D)
    log_weights: Tensor  # (B, N, M)
    agent_speed: Tensor  # (B, N)
    agent_path: Tensor  # (B, N, T, 2)
    warm_start: Tensor | None  # (B, T, 2)
    candidate_cost: Tensor | None  # (B, C)


TENSOR_FIELDS = ("ego", "reference", "means", "covs", "probs", "particles", "log_weights", "agent_speed",
                 "agent_path", "warm_start", "candidate_cost")


def draw_inputs(rng: np.random.Generator) -> Inputs:
    """A random valid scene: B 1-3, N 0-4, K 1-4, T 1-12, M 1-20, C 1-3, float32 or float64."""
    B, N, K = int(rng.integers(1, 4)), int(rng.integers(0, 5)), int(rng.integers(1, 5))
    T, M, C = int(rng.integers(1, 13)), int(rng.integers(1, 21)), int(rng.integers(1, 4))
    dtype = torch.float64 if rng.random() < 0.3 else torch.float32
    s = random_scene(B, num_agents=max(N, 1), num_modes=K, horizon=T, num_particles=M,
                     seed=int(rng.integers(2 ** 31)), dtype=dtype)
    p, b = s.prediction, s.belief
    sl = slice(0, N)  # N = 0: no agents at all
    ref = s.reference[:, None].repeat(1, C, 1, 1)
    ref[:, 1:, :, 1] += torch.as_tensor(rng.uniform(-4, 4, size=(B, C - 1, 1)), dtype=dtype)
    mask = p.mask[:, sl].clone()
    if N and rng.random() < 0.3:
        mask = torch.as_tensor(rng.random((B, N)) < 0.6)
    warm = torch.as_tensor(rng.normal(0, 1, size=(B, T, 2)), dtype=dtype) if rng.random() < 0.5 else None
    cost = torch.as_tensor(rng.uniform(0, 10, size=(B, C)), dtype=dtype) if rng.random() < 0.3 else None
    return Inputs(ego=s.ego.state, reference=ref, means=p.means[:, sl], covs=p.covs[:, sl], probs=p.probs[:, sl],
                  mask=mask, particles=b.particles[:, sl], log_weights=b.log_weights[:, sl],
                  agent_speed=s.agents.speed[:, sl], agent_path=s.agents.path[:, sl], warm_start=warm,
                  candidate_cost=cost)


def _poke(t: Tensor | None, value: float, rng: np.random.Generator) -> Tensor | None:
    """A copy of ``t`` with ``value`` at one random entry."""
    if t is None or t.numel() == 0:
        return t
    t = t.clone()
    flat = t.view(-1)
    flat[int(rng.integers(flat.numel()))] = value
    return t


def _field_mutation(field: str, value: float) -> Callable[[Inputs, np.random.Generator], Inputs]:
    def mutate(x: Inputs, rng: np.random.Generator) -> Inputs:
        return dataclasses.replace(x, **{field: _poke(getattr(x, field), value, rng)})
    return mutate


def _replace(**fns) -> Callable[[Inputs, np.random.Generator], Inputs]:
    def mutate(x: Inputs, rng: np.random.Generator) -> Inputs:
        return dataclasses.replace(x, **{k: f(x, rng) for k, f in fns.items()})
    return mutate


def _covs_at(x: Inputs, rng, m: list[list[float]]) -> Tensor:
    if x.covs.numel() == 0:
        return x.covs
    c = x.covs.clone()
    idx = tuple(int(rng.integers(s)) for s in c.shape[:-2])
    c[idx] = torch.tensor(m, dtype=c.dtype)
    return c


MUTATIONS: dict[str, Callable[[Inputs, np.random.Generator], Inputs]] = {"none": lambda x, rng: x}
for _f in TENSOR_FIELDS:
    MUTATIONS[f"nan_{_f}"] = _field_mutation(_f, math.nan)
    MUTATIONS[f"inf_{_f}"] = _field_mutation(_f, math.inf)
    MUTATIONS[f"huge_{_f}"] = _field_mutation(_f, 1e30)
    MUTATIONS[f"float64_{_f}"] = _replace(**{_f: lambda x, rng, f=_f: None if getattr(x, f) is None
                                             else getattr(x, f).double()})
MUTATIONS.update({
    "far_agents": _replace(means=lambda x, rng: x.means + 10.0 ** rng.uniform(3, 5.9)),
    "far_means_1e7": _replace(means=lambda x, rng: x.means + 1e7),
    "fast_ego": _replace(ego=lambda x, rng: x.ego * torch.tensor([1, 1, 1, 10.0 ** rng.uniform(1, 5)],
                                                                 dtype=x.ego.dtype)),
    "agents_on_ego": _replace(means=lambda x, rng: torch.zeros_like(x.means) + x.ego[:, None, None, None, :2]),
    "int_means": _replace(means=lambda x, rng: x.means.long()),
    "int_ego": _replace(ego=lambda x, rng: x.ego.long()),
    "non_spd_cov": _replace(covs=lambda x, rng: _covs_at(x, rng, [[1.0, 2.0], [2.0, 1.0]])),
    "asymmetric_cov": _replace(covs=lambda x, rng: _covs_at(x, rng, [[1.0, 0.5], [-0.5, 1.0]])),
    "zero_cov": _replace(covs=lambda x, rng: _covs_at(x, rng, [[0.0, 0.0], [0.0, 0.0]])),
    "tiny_covs": _replace(covs=lambda x, rng: x.covs * 1e-9),
    "huge_covs": _replace(covs=lambda x, rng: x.covs * 1e6),
    "probs_times_2": _replace(probs=lambda x, rng: x.probs * 2),
    "negative_prob": _replace(probs=lambda x, rng: _poke(x.probs, -0.5, rng)),
    "one_hot_probs": _replace(probs=lambda x, rng: torch.nn.functional.one_hot(
        torch.zeros(x.probs.shape[:2], dtype=torch.long), x.probs.shape[-1]).to(x.probs.dtype)),
    "unnormalised_weights": _replace(log_weights=lambda x, rng: x.log_weights + 1.0),
    "all_weights_-inf": _replace(log_weights=lambda x, rng: torch.full_like(x.log_weights, -math.inf)),
    "particles_D2": _replace(particles=lambda x, rng: x.particles[..., :2]),
    "particles_D4": _replace(particles=lambda x, rng: torch.cat([x.particles, x.particles[..., :1]], -1)),
    "agents_batch+1": _replace(agent_speed=lambda x, rng: torch.cat([x.agent_speed, x.agent_speed[:1]]),
                               agent_path=lambda x, rng: torch.cat([x.agent_path, x.agent_path[:1]])),
    "prediction_batch+1": _replace(means=lambda x, rng: torch.cat([x.means, x.means[:1]]),
                                   covs=lambda x, rng: torch.cat([x.covs, x.covs[:1]]),
                                   probs=lambda x, rng: torch.cat([x.probs, x.probs[:1]]),
                                   mask=lambda x, rng: torch.cat([x.mask, x.mask[:1]])),
    "reference_short": _replace(reference=lambda x, rng: x.reference[:, :, :-1]),
    "warm_short": _replace(warm_start=lambda x, rng: None if x.warm_start is None else x.warm_start[:, :-1]),
    "warm_huge_finite": _replace(warm_start=lambda x, rng: torch.full(
        (x.ego.shape[0], x.means.shape[3] if x.means.dim() == 5 else 1, 2), 1e5, dtype=x.ego.dtype)),
    "padding_garbage": _replace(mask=lambda x, rng: torch.zeros_like(x.mask),
                                means=lambda x, rng: torch.full_like(x.means, math.nan)),
    "mask_not_bool": _replace(mask=lambda x, rng: x.mask.to(x.means.dtype)),
})


def _bounds_ok(u: Tensor, cfg: PlannerConfig) -> bool:
    (alo, ahi), (wlo, whi) = cfg.accel_bounds, cfg.yaw_rate_bounds
    tol = 1e-5
    a, w = u[..., 0], u[..., 1]
    return bool(((a >= alo - tol) & (a <= ahi + tol) & (w >= wlo - tol) & (w <= whi + tol)).all())


def run_case(x: Inputs, planner: Planner) -> str:
    """Plan on ``x`` and classify the outcome (module docstring)."""
    cfg = planner.cfg
    try:
        result = planner.plan(
            EgoState(x.ego), x.reference, GaussianMixture(x.means, x.covs, x.probs, x.mask),
            ParticleBelief(x.particles, x.log_weights), AgentReference(x.agent_speed, x.agent_path),
            warm_start=x.warm_start, candidate_cost=x.candidate_cost)
    except ValueError as e:
        return "rejected" if FIELD_MESSAGE.match(str(e)) else "unnamed_error"
    except Exception:
        return "crash"
    if not (bool(torch.isfinite(result.controls).all()) and bool(torch.isfinite(result.states).all())):
        return "nan_plan"
    if not _bounds_ok(result.controls, cfg):
        return "out_of_bounds"
    d = result.diagnostics
    values = [d.total, d.info_per_agent, d.risk, d.constraint_violation, *d.terms.values()]
    if not all(bool(torch.isfinite(v).all()) for v in values):
        return "nonfinite_diagnostics"
    return "ok"


def fuzz(cases: int, seed: int = 0, planners: tuple[str, ...] = PLANNERS, iterations: int = 5,
         log: Callable[[str], None] | None = None) -> dict[str, Counter]:
    """Run ``cases`` cases per planner; returns planner -> Counter of outcomes, and
    the defects (outcome, mutation) in ``result["defects"]``."""
    rng = np.random.default_rng(seed)
    names = list(MUTATIONS)
    out: dict[str, Counter] = {p: Counter() for p in planners}
    out["defects"] = Counter()
    for p in planners:
        planner = Planner(PlannerConfig(name=p, iterations=iterations))
        for _ in range(cases):
            mutation = names[int(rng.integers(len(names)))]
            x = MUTATIONS[mutation](draw_inputs(rng), rng)
            outcome = run_case(x, planner)
            out[p][outcome] += 1
            if outcome in DEFECTS:
                out["defects"][(p, outcome, mutation)] += 1
                if log:
                    log(f"{p}: {outcome} after {mutation}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m torchprobe.fuzz", description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=300, help="cases per planner (default 300)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--iterations", type=int, default=5, help="Adam iterations per plan (default 5)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    res = fuzz(args.cases, args.seed, tuple(args.planners.split(",")), args.iterations,
               log=lambda m: print(m, file=sys.stderr))
    defects = res.pop("defects")
    for p, c in res.items():
        print(f"{p:<11} " + "  ".join(f"{k} {v}" for k, v in sorted(c.items())))
    print(f"defects: {sum(defects.values())}")
    for (p, outcome, mutation), n in sorted(defects.items()):
        print(f"  {p} {outcome} after {mutation}: {n}")
    return 1 if defects else 0


if __name__ == "__main__":
    sys.exit(main())
