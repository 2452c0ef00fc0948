"""The planner's Adam solve in one native call (``torchprobe/native/solve.cpp``).

Same iterations, stall test and best iterate as :meth:`Planner._solve`, with the
objective's forward and backward written out by hand instead of autograd; the
autograd solve stays the reference (tests/test_native_solve.py). A scene's rows
(candidate references x guesses) read its predictions and belief from the
scene-level tensors, not from copies.

Covered: the three planners' objectives (utility, soft barrier, the "kl"
information term, CC-MPC's chance term with its multiplier updates) and the
safety layer's footprint term. The "expected" information variant and
``compile=True`` keep the torch solve.
"""
from __future__ import annotations

import torch

from ..config import PlannerConfig
from ..native import resolve
from ..costs.footprint import footprint_static
from ..scene import PreparedScene
from .row_values import RowValues
from .squash import centre_half, unsquash

Tensor = torch.Tensor


def native_solve_applies(cfg: PlannerConfig, device) -> bool:
    """Whether :func:`native_solve` covers this planner on ``device`` (its backend
    resolving to the native kernels)."""
    oc = cfg.effective_objective()
    if cfg.compile or (oc.alpha3 > 0 and oc.info.variant != "kl"):
        return False
    return resolve(cfg.backend, device)


#: the columns of the native solve's unweighted terms
_TERM_COLUMNS = {"utility": 0, "safety": 1, "information": 2, "footprint": 3, "chance": 4}


def native_solve(cfg: PlannerConfig, scene: PreparedScene, state0: Tensor, reference: Tensor, u0: Tensor,
                 bounds: Tensor, term_names: tuple[str, ...]):
    """:meth:`Planner._solve` for rows that are ``scene``'s scenes each repeated
    ``R / B`` times (scene-major), with their own start ``state0 (R, 4)`` and
    ``reference (R, T+1, 4)``, and the objective at each row's best iterate, so
    that the planner needs no evaluation of its own. ``term_names``: the objective's
    terms of non-zero weight (all among utility, safety, information, footprint, chance).
    Returns best controls (R, T, 2), iterations (R,), converged (R,), history
    (iterations run, R), aux, :class:`RowValues`."""
    args, aux = _arguments(cfg, scene, state0, reference, u0, unsquash(u0, centre_half(bounds)), bounds)
    best_u, best_f, iters, converged, history, states, terms, risk, info, viol = torch.ops.torchprobe.adam_solve(*args)
    ran = int(iters.max()) if iters.numel() else 0
    values = RowValues(total=best_f, terms={name: terms[:, _TERM_COLUMNS[name]] for name in term_names},
                       states=states, risk=risk, info_per_agent=info,
                       violation=viol if cfg.name == "cc_mpc" else None)
    return best_u, iters, converged, history[:ran], aux, values


def native_objective(cfg: PlannerConfig, scene: PreparedScene, rows: PreparedScene, z: Tensor,
                     bounds: Tensor) -> tuple[Tensor, Tensor]:
    """What each iteration of :func:`native_solve` evaluates: the objective (R,) of the
    controls ``squash(z, bounds)`` (z (R, T, 2)) and its gradient with respect to z."""
    args, _ = _arguments(cfg, scene, rows.state0, rows.reference, z, z, bounds)
    f, grad = torch.ops.torchprobe.adam_objective(*args)
    return f, grad


def _arguments(cfg: PlannerConfig, scene: PreparedScene, state0: Tensor, reference: Tensor, u0: Tensor, z0: Tensor,
               bounds: Tensor) -> tuple[list, dict]:
    """The operators' arguments (solve.cpp's schema) and the solver's aux."""
    resolve("native", u0.device)  # loads the operators, or raises NativeBuildError saying why
    oc = scene.cfg
    R, T = u0.shape[:2]
    per = R // scene.batch_size
    p = scene.prediction
    info = oc.alpha3 > 0
    if info and scene.static_logits is None:
        raise ValueError("information term needs a belief and agent references (prepare_scene(belief=..., agents=...))")
    aux: dict = {}
    foot_args: list = [None] * 8
    steps: list[int] = []
    foot_consts: list[float] = []
    first_free = T
    if cfg.safety.enabled:
        bodies, guarded, screen2, offsets, rss, fc = footprint_static(p.means, p.probs, scene.mask, cfg.safety,
                                                                      -cfg.accel_bounds[0], oc.dt, native=True)
        steps = list(rss)
        # the native kernels take the constants without first_free (fused.FootprintBarrier's order)
        foot_consts, first_free = [*fc[:7], fc[8]], fc[7]
        foot_args = [bodies.middle, bodies.tangent, screen2, bodies.extra, guarded, bodies.at, bodies.velocity,
                     offsets]
        # what the final check reads: the scene-level bodies, `per` rows to a scene
        aux["safety_scene"] = (bodies, guarded > 0, per)
    if info:
        S_k, Cbar, phi = scene.info_static
        info_args = [scene.static_logits, phi, scene.log_weights, S_k, Cbar]
    else:
        info_args = [None] * 5
    (alo, ahi), (ylo, yhi) = bounds.tolist()  # as centre_half's, in Python floats
    consts = [oc.dt, oc.alpha1, oc.alpha2, oc.alpha3 if info else 0.0, oc.risk.alpha, oc.barrier.L, oc.barrier.beta,
              oc.behaviour.distance_cap, oc.info.tau, cfg.lr, cfg.tol,
              cfg.safety.weight if cfg.safety.enabled else 0.0,
              0.5 * (alo + ahi), 0.5 * (ylo + yhi), 0.5 * (ahi - alo), 0.5 * (yhi - ylo),
              *scene.q.tolist(), *scene.r.tolist(), oc.turn_speed, *cfg.betas]
    ints = [cfg.iterations, cfg.patience, int(oc.utility.frame == "reference"), int(oc.risk.about == "reference"),
            int(oc.info.tau_scale == "per_mode")]
    args = [state0, z0, u0, reference, per, p.means, scene.prec, scene.bures2, p.probs, scene.mask,
            *info_args, *foot_args, steps, foot_consts, first_free, consts, ints, *_chance_arguments(cfg, scene)]
    return args, aux


def _chance_arguments(cfg: PlannerConfig, scene: PreparedScene) -> list:
    """CC-MPC's plan-independent inputs at scene level (what Planner._solve keeps in aux):
    circle centres (S, N, K, Cc, 2, T, planar: the kernel's loops run over the steps),
    extra pair distance (S, N, K, T), covariance entries (3, S, N, K, T), the ego's circle
    offsets (Cc) and (z, r_safe, rho, every)."""
    if cfg.name != "cc_mpc":
        return [None, None, None, None, []]
    from ..chance import agent_circles, circle_offsets, covariance_entries

    c = cfg.chance
    p = scene.prediction
    dtype, device = p.means.dtype, p.means.device
    if c.circles > 1:
        centres, extra = agent_circles(p.means, c.circles, c.length, c.width, c.r_safe)
        extra = extra[..., 0, 0]
    else:  # chance_margins' single point per vehicle
        centres, extra = p.means[..., None, :], torch.zeros(p.means.shape[:-1], dtype=dtype, device=device)
    z = float(torch.special.ndtri(torch.tensor(1.0 - c.epsilon, dtype=torch.float64)))
    planar = centres.permute(0, 1, 2, 4, 5, 3).contiguous()
    return [planar, extra, torch.stack(covariance_entries(p.covs)), circle_offsets(c.circles, c.length, dtype, device),
            [z, c.r_safe, c.penalty, float(c.multiplier_every)]]
