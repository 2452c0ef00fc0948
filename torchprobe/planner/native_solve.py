"""The planner's Adam solve in one native call (``torchprobe/native/solve.cpp``).

Same iterations, stall test and best iterate as :meth:`Planner._solve`, with the
objective's forward and backward written out by hand instead of autograd; the
autograd solve stays the reference (tests/test_native_solve.py). A scene's rows
(candidate references x guesses) read its predictions and belief from the
scene-level tensors, not from copies.

Covered: the probing and no-probing objectives (utility, soft barrier, the "kl"
information term) and the safety layer's footprint term. CC-MPC's chance
constraints, the "expected" information variant and ``compile=True`` keep the
torch solve.
"""
from __future__ import annotations

import torch

from ..config import PlannerConfig
from ..native import resolve
from ..costs.footprint import footprint_static
from ..scene import PreparedScene
from .squash import centre_half, unsquash

Tensor = torch.Tensor


def native_solve_applies(cfg: PlannerConfig, device) -> bool:
    """Whether :func:`native_solve` covers this planner on ``device`` (its backend
    resolving to the native kernels)."""
    oc = cfg.effective_objective()
    if cfg.name == "cc_mpc" or cfg.compile or (oc.alpha3 > 0 and oc.info.variant != "kl"):
        return False
    return resolve(cfg.backend, device)


def native_solve(cfg: PlannerConfig, scene: PreparedScene, rows: PreparedScene, u0: Tensor, bounds: Tensor):
    """:meth:`Planner._solve` for ``rows`` = ``scene`` with each scene repeated
    ``R / B`` times (scene-major). Returns best controls (R, T, 2), best objective (R,),
    iterations (R,), converged (R,), history (iterations run, R), aux."""
    args, aux = _arguments(cfg, scene, rows, u0, unsquash(u0, bounds), bounds)
    best_u, best_f, iters, converged, history = torch.ops.torchprobe.adam_solve(*args)
    ran = int(iters.max()) if iters.numel() else 0
    return best_u, best_f, iters, converged, history[:ran], aux


def native_objective(cfg: PlannerConfig, scene: PreparedScene, rows: PreparedScene, z: Tensor,
                     bounds: Tensor) -> tuple[Tensor, Tensor]:
    """What each iteration of :func:`native_solve` evaluates: the objective (R,) of the
    controls ``squash(z, bounds)`` (z (R, T, 2)) and its gradient with respect to z."""
    args, _ = _arguments(cfg, scene, rows, z, z, bounds)
    f, grad = torch.ops.torchprobe.adam_objective(*args)
    return f, grad


def _arguments(cfg: PlannerConfig, scene: PreparedScene, rows: PreparedScene, u0: Tensor, z0: Tensor,
               bounds: Tensor) -> tuple[list, dict]:
    """The operators' arguments (solve.cpp's schema) and the solver's aux."""
    resolve("native", u0.device)  # loads the operators, or raises NativeBuildError saying why
    oc = rows.cfg
    R, T = u0.shape[:2]
    per = R // scene.batch_size
    device = u0.device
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
        # what the final check and the final evaluation (FootprintTerm's cache) read, per row
        scene_of = torch.arange(R, device=device) // per
        aux["safety_bodies"] = bodies.rows(scene_of)
        aux["safety_static"] = (aux["safety_bodies"], guarded[scene_of], screen2[scene_of], offsets, rss, fc, True)
    if info:
        S_k, Cbar, phi = scene.info_static
        info_args = [scene.static_logits, phi, scene.log_weights, S_k, Cbar]
    else:
        info_args = [None] * 5
    centre, half = centre_half(bounds)
    consts = [oc.dt, oc.alpha1, oc.alpha2, oc.alpha3 if info else 0.0, oc.risk.alpha, oc.barrier.L, oc.barrier.beta,
              oc.behaviour.distance_cap, oc.info.tau, cfg.lr, cfg.tol,
              cfg.safety.weight if cfg.safety.enabled else 0.0,
              *centre.tolist(), *half.tolist(), *rows.q.tolist(), *rows.r.tolist()]
    ints = [cfg.iterations, cfg.patience, int(oc.utility.frame == "reference"), int(oc.risk.about == "reference"),
            int(oc.info.tau_scale == "per_mode")]
    args = [rows.state0, z0, u0, rows.reference, per, p.means, scene.prec, scene.bures2, p.probs, scene.mask,
            *info_args, *foot_args, steps, foot_consts, first_free, consts, ints]
    return args, aux
