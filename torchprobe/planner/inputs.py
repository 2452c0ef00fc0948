"""The planner's boundary: every input checked before a solve.

One call, :func:`check_plan_inputs`, so that a wrong input is a ``ValueError``
naming the field and what it saw, never a raw error from inside torch or a
silently dropped candidate.
"""
from __future__ import annotations

from typing import Optional

import torch

from ..behaviour import NUM_FEATURES
from ..types import (MAX_ABS, PROB_ATOL, SYM_RTOL, AgentReference, EgoState, GaussianMixture, ParticleBelief,
                     _check_finite, _check_magnitude, _check_probability_rows, _check_tensor, _shape,
                     check_consistent)

Tensor = torch.Tensor


def _expect(name: str, value, cls) -> None:
    if not isinstance(value, cls):
        raise ValueError(f"{name}: expected a {cls.__name__}, got {type(value).__name__}")


def check_plan_inputs(ego: EgoState, reference: Tensor, prediction: GaussianMixture,
                      belief: Optional[ParticleBelief] = None, agents: Optional[AgentReference] = None,
                      warm_start: Optional[Tensor] = None, candidate_cost: Optional[Tensor] = None,
                      candidate_probs: Optional[Tensor] = None, native: bool = False) -> None:
    """Raise ``ValueError`` naming the field unless the inputs fit together.

    With ``native`` (the native kernels loaded) well-formed CPU inputs are first read
    in one C++ pass (``plan_inputs_ok``, stricter than the checks below near their
    tolerances); only where it finds something do the checks below run and name it.

    Args:
        ego: EgoState (B, 4).
        reference: (B, C, T+1, 4), every candidate checked (finite, in range).
        prediction: GaussianMixture (B, N, K, T, ·).
        belief: ParticleBelief (B, N, M, D = 3), checked whenever given.
        agents: AgentReference (B, N, ·).
        warm_start: (B, T, 2) finite controls.
        candidate_cost: (B, C) finite selection costs.
        candidate_probs: (B, C, N, K) mode probabilities per candidate: finite, non-negative,
            each real agent's row summing to 1.

    Checks each type's own ``validate()``, then: floating point, one dtype and one
    device across all inputs but ``candidate_cost``, the batch size B, the agent count N and the horizon T
    everywhere, the behaviour dimension D against the reward model's.
    """
    if native and _well_formed(ego, reference, prediction, belief, agents, warm_start, candidate_cost,
                               candidate_probs):
        b, a = belief, agents
        if torch.ops.torchprobe.plan_inputs_ok(
                ego.state, reference, prediction.means, prediction.covs, prediction.probs, prediction.mask,
                None if b is None else b.particles, None if b is None else b.log_weights,
                None if a is None else a.speed, None if a is None else a.path, warm_start, candidate_cost,
                candidate_probs, MAX_ABS, PROB_ATOL, SYM_RTOL):
            return
    _expect("ego", ego, EgoState)
    _expect("prediction", prediction, GaussianMixture)
    ego.validate()
    prediction.validate()
    B, N, T = ego.batch_size, prediction.num_agents, prediction.horizon
    _check_tensor("reference", reference, 4, (4,), floating=True)
    if tuple(reference.shape[:1]) + tuple(reference.shape[2:]) != (B, T + 1, 4):
        raise ValueError(f"reference: expected shape (B={B}, C, T+1={T + 1}, 4), got {_shape(reference)}")
    if reference.shape[1] < 1:
        raise ValueError(f"reference: expected at least one candidate, got shape {_shape(reference)}")
    _check_finite("reference", reference)
    _check_magnitude("reference", reference)
    if prediction.batch_size != B:
        raise ValueError(f"prediction.means: expected batch {B} (the ego's), got {prediction.batch_size}")
    if belief is not None:
        _expect("belief", belief, ParticleBelief)
        belief.validate(dim=NUM_FEATURES)
        if tuple(belief.particles.shape[:2]) != (B, N):
            raise ValueError(f"belief.particles: expected leading dims (B={B}, N={N}), "
                             f"got {_shape(belief.particles)}")
    if agents is not None:
        _expect("agents", agents, AgentReference)
        agents.validate(N, T, batch_size=B)
    if warm_start is not None:
        _check_tensor("warm_start", warm_start, 3, (2,), floating=True)
        if tuple(warm_start.shape) != (B, T, 2):
            raise ValueError(f"warm_start: expected shape {(B, T, 2)}, got {_shape(warm_start)}")
        _check_finite("warm_start", warm_start)
        _check_magnitude("warm_start", warm_start)
    if candidate_cost is not None:
        _check_tensor("candidate_cost", candidate_cost, 2, floating=True)
        if tuple(candidate_cost.shape) != (B, reference.shape[1]):
            raise ValueError(f"candidate_cost: expected shape {(B, reference.shape[1])}, got {_shape(candidate_cost)}")
        _check_finite("candidate_cost", candidate_cost)
    if candidate_probs is not None:
        _check_candidate_probs(candidate_probs, prediction, reference.shape[1])
    check_consistent({
        "ego.state": ego.state, "reference": reference, "prediction.means": prediction.means,
        "belief.particles": None if belief is None else belief.particles,
        "agents.speed": None if agents is None else agents.speed,
        "warm_start": warm_start, "candidate_probs": candidate_probs,
    })  # candidate_cost is not: a ranking, converted to the scores' dtype and device


def _well_formed(ego, reference, prediction, belief, agents, warm_start, candidate_cost, candidate_probs) -> bool:
    """Whether every input has the type, shape, dtype and device the checks below
    require, with all floating tensors on the CPU (what ``plan_inputs_ok`` reads);
    never raises: anything else goes to the checks that name it."""
    if not (isinstance(ego, EgoState) and isinstance(prediction, GaussianMixture) and isinstance(reference, Tensor)):
        return False
    p = prediction
    m = p.means
    if not (isinstance(m, Tensor) and m.dim() == 5 and m.shape[-1] == 2 and m.dtype in (torch.float32, torch.float64)
            and m.device.type == "cpu"):
        return False
    B, N, K, T, _ = m.shape
    dt, dev = m.dtype, m.device

    def fits(t, shape) -> bool:
        return isinstance(t, Tensor) and t.dtype == dt and t.device == dev and tuple(t.shape) == shape

    C = reference.shape[1] if reference.dim() == 4 else 0
    if not (C >= 1 and fits(ego.state, (B, 4)) and fits(reference, (B, C, T + 1, 4))
            and fits(p.covs, (B, N, K, T, 2, 2)) and fits(p.probs, (B, N, K))):
        return False
    if not (isinstance(p.mask, Tensor) and p.mask.dtype == torch.bool and p.mask.device == dev
            and tuple(p.mask.shape) == (B, N)):
        return False
    if belief is not None:
        if not (isinstance(belief, ParticleBelief) and isinstance(belief.particles, Tensor)
                and belief.particles.dim() == 4):
            return False
        M = belief.particles.shape[2]
        if not (M >= 1 and fits(belief.particles, (B, N, M, NUM_FEATURES)) and fits(belief.log_weights, (B, N, M))):
            return False
    if agents is not None and not (isinstance(agents, AgentReference) and fits(agents.speed, (B, N))
                                   and fits(agents.path, (B, N, T, 2))):
        return False
    if warm_start is not None and not fits(warm_start, (B, T, 2)):
        return False
    if candidate_cost is not None and not (isinstance(candidate_cost, Tensor) and candidate_cost.is_floating_point()
                                           and candidate_cost.device.type == "cpu"
                                           and tuple(candidate_cost.shape) == (B, C)):
        return False
    return candidate_probs is None or fits(candidate_probs, (B, C, N, K))


def _check_candidate_probs(probs: Tensor, prediction: GaussianMixture, C: int) -> None:
    B, N, K = prediction.batch_size, prediction.num_agents, prediction.num_modes
    _check_tensor("candidate_probs", probs, 4, floating=True)
    if tuple(probs.shape) != (B, C, N, K):
        raise ValueError(f"candidate_probs: expected shape (B={B}, C={C}, N={N}, K={K}), got {_shape(probs)}")
    real = prediction.mask[:, None, :].expand(B, C, N)
    _check_finite("candidate_probs", probs, real[..., None].expand_as(probs))
    _check_probability_rows("candidate_probs", probs, real, "(scene, candidate, agent)")
