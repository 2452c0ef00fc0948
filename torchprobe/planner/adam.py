"""The batched Adam MPC solve: one code path for the probing, no-probing and
CC-MPC planners (DESIGN.md items 10-11, Baselines).

Adam runs on unconstrained variables z (controls u = squash(z)) for all rows
of the batch at once (scenes x candidate references x initial guesses). Each
row stops on its own when its objective stalls; the best iterate of each row
is kept (Adam is not monotone) and the best row of each scene is returned.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import torch

from ..config import PlannerConfig
from ..costs.chance import ChanceTerm
from ..costs.footprint import FootprintTerm
from ..dynamics import applied_controls
from ..native import resolve
from ..objective import Objective
from ..safety.layer import agent_bodies, check_bodies, guarded_modes
from ..scene import PreparedScene, prepare_scene, repeat_scene, with_mode_probs, with_reference
from ..types import AgentReference, EgoState, GaussianMixture, ParticleBelief
from .fallback import braking_plan, escape_plan, fallback_accels
from .guesses import initial_guesses
from .inputs import check_plan_inputs
from .native_solve import native_solve, native_solve_applies
from .row_values import RowValues
from .squash import centre_half, squash, unsquash

Tensor = torch.Tensor

_EPS = 1e-8


@dataclass
class PlanDiagnostics:
    """Per-scene diagnostics of one replanning step (B = scenes).

    Fields:
        terms: name -> (B,) unweighted cost term values of the returned plan.
        total: (B,) objective of the returned plan (its own planner's objective).
        info_per_agent: (B, N) Info^i of the returned plan (zeros without probing).
        risk: (B, N, K, T) mode risk along the returned plan.
        iterations: (B,) Adam iterations used by the chosen row.
        converged: (B,) bool, the chosen row stopped early on its tolerance.
        fell_back: (B,) bool, the solve was non-finite and the braking plan was used.
        chosen: (B,) index of the winning initial guess / candidate row.
        constraint_violation: (B,) [m] largest chance-constraint violation (cc_mpc; zeros otherwise).
        history: (iterations, B) best objective so far per scene (min over its rows), per iteration.
        candidate_scores: (B, C) the selection score of each candidate reference (its best
            guess's objective + selection cost + feasibility penalty; inf where non-finite,
            or where none of its guesses passes the safety check).
        safety_intervened: (B,) bool, no solved plan passed the safety check and the
            fallback's escape (:func:`~torchprobe.planner.escape_plan`) was returned instead.
        safety_rejected: (B,) how many of the scene's solved rows (candidates x guesses)
            failed the check.
        safety_ok: (B,) bool, the returned plan passes the check (True with the layer off).
        safety_margin: (B,) [m] smallest cover-to-cover margin of the returned plan to a
            guarded mode (inf where none, or with the layer off).
    """

    terms: dict[str, Tensor]
    total: Tensor
    info_per_agent: Tensor
    risk: Tensor
    iterations: Tensor
    converged: Tensor
    fell_back: Tensor
    chosen: Tensor
    constraint_violation: Tensor
    history: Tensor = field(repr=False)
    candidate_scores: Optional[Tensor] = field(default=None, repr=False)
    safety_intervened: Optional[Tensor] = None
    safety_rejected: Optional[Tensor] = None
    safety_ok: Optional[Tensor] = None
    safety_margin: Optional[Tensor] = None


@dataclass
class PlanResult:
    """controls (B, T, 2) [a, ω], states (B, T+1, 4), diagnostics."""

    controls: Tensor
    states: Tensor
    diagnostics: PlanDiagnostics


def build_objective(cfg: PlannerConfig) -> Objective:
    """The objective of the named planner: cost terms and weights from the config."""
    obj = Objective.from_config(cfg.effective_objective())
    if cfg.name == "cc_mpc":
        obj.terms.append(ChanceTerm(1.0, cfg.chance))
    if cfg.safety.enabled:
        obj.terms.append(FootprintTerm(cfg.safety.weight, cfg.safety, brake=-cfg.accel_bounds[0]))
    for term in obj.terms:
        term.backend = cfg.backend
    return obj


class Planner:
    """Batched receding-horizon planner.

    Example:
        planner = Planner(PlannerConfig(name="probing"))
        result = planner.plan(ego, reference, prediction, belief, agents)
        u0 = result.controls[:, 0]          # (B, 2) command to apply now
        warm = result.controls              # pass as warm_start next step
    """

    def __init__(self, cfg: PlannerConfig | None = None):
        self.cfg = cfg or PlannerConfig()
        self.objective = build_objective(self.cfg)

    # ------------------------------------------------------------------ public

    def plan(self, ego: EgoState, reference: Tensor, prediction: GaussianMixture,
             belief: Optional[ParticleBelief] = None, agents: Optional[AgentReference] = None,
             warm_start: Optional[Tensor] = None, validate: bool = True,
             candidate_cost: Optional[Tensor] = None, candidate_probs: Optional[Tensor] = None) -> PlanResult:
        """Plan for every scene of the batch.

        Args:
            ego: EgoState (B, 4).
            reference: (B, T+1, 4), or (B, C, T+1, 4) for C candidate references
                per scene (e.g. one per gap), all solved in the same batch.
            prediction: GaussianMixture (B, N, K, T, ·).
            belief, agents: required by the probing planner.
            warm_start: (B, T, 2) previous solution already shifted one step
                (:func:`torchprobe.planner.shift_controls`), used by the "warm" guess.
            validate: check all inputs first (raises ValueError naming the field).
            candidate_cost: optional (B, C), added to each candidate's objective when
                the best row is chosen (not optimised: it ranks the candidates, e.g.
                by the progress a gap gives up, see :mod:`torchprobe.runner.reference`).
            candidate_probs: optional (B, C, N, K), the mode probabilities each candidate's
                rows weigh the modes by instead of ``prediction.probs`` (how likely a
                driver is to yield can depend on the candidate, see
                :mod:`torchprobe.runner.driver_modes`); the escape fallback keeps
                ``prediction.probs``.
        """
        cfg = self.cfg
        oc = cfg.effective_objective()
        if not isinstance(reference, torch.Tensor):
            raise ValueError(f"reference: expected a torch.Tensor, got {type(reference).__name__}")
        if reference.dim() == 3:
            reference = reference[:, None]
        if reference.dim() != 4 or reference.shape[-1] != 4:
            raise ValueError(f"reference: expected (B, T+1, 4) or (B, C, T+1, 4), got {tuple(reference.shape)}")
        B, C = reference.shape[:2]
        use_belief = oc.alpha3 > 0
        native = resolve(cfg.backend, reference.device)
        if validate:
            check_plan_inputs(ego, reference, prediction, belief, agents, warm_start, candidate_cost, candidate_probs,
                              native=native)
        # check_plan_inputs covered everything prepare_scene would validate
        scene = prepare_scene(ego, reference[:, 0], prediction, oc, belief if use_belief else None,
                              agents if use_belief else None, validate=False, native=native)
        T = scene.horizon
        dtype, device = scene.state0.dtype, scene.state0.device
        G = len(cfg.guesses)

        # rows: scene-major, then candidate reference, then guess. With candidate_probs
        # the solve's scenes are (scene, candidate) pairs, each with its own p_k.
        solved = scene
        if candidate_probs is not None:
            N, K = prediction.num_agents, prediction.num_modes
            solved = with_mode_probs(repeat_scene(scene, C), candidate_probs.reshape(B * C, N, K).to(dtype))
        per = B * C * G // solved.batch_size
        ref_rows = reference[:, :, None].expand(B, C, G, T + 1, 4).reshape(B * C * G, T + 1, 4)
        u0 = initial_guesses(cfg.guesses, warm_start, B, T, cfg.accel_bounds, cfg.yaw_rate_bounds, dtype, device,
                             reference=reference, dt=oc.dt).reshape(B * C * G, T, 2)

        bounds = torch.tensor([cfg.accel_bounds, cfg.yaw_rate_bounds], dtype=dtype, device=device)
        if native_solve_applies(cfg, device):  # the whole solve in one C++ call; _solve is its reference
            # the native solve reads the scene-level tensors: only the rows' starts and references are its own
            names = tuple(t.name for t in self.objective.terms if t.weight != 0.0)
            best_u, iters, converged, history, aux, final = native_solve(
                cfg, solved, solved.state0[:, None].expand(-1, per, 4).reshape(-1, 4), ref_rows, u0, bounds, names)
            rows = None
        else:
            rows = with_reference(repeat_scene(solved, per), ref_rows)
            best_u, _, iters, converged, history, aux = self._solve(rows, u0, bounds)
            with torch.no_grad():
                final = RowValues.from_objective(self.objective(rows, best_u, aux))

        with torch.no_grad():
            score = final.total.clone()
            viol = final.violation
            if viol is not None:
                # prefer feasible plans; among infeasible ones, the least violating
                score = score + 1e6 * viol
            if candidate_cost is not None:
                score = score + candidate_cost.to(score).repeat_interleave(G, dim=1).reshape(-1)
            score = score.nan_to_num(nan=math.inf, posinf=math.inf, neginf=math.inf)  # never chosen
            brake = -cfg.accel_bounds[0]
            if cfg.safety.enabled:  # a row that fails the final check is never chosen
                score, row_ok, row_margin, rejected = self._safe_scores(score, final.states, rows, aux, B, oc.dt)
            chosen = score.view(B, C * G).argmin(dim=1)
            cand_scores = score.view(B, C, G).amin(dim=2)
            pick = torch.arange(B, device=device) * (C * G) + chosen

            states = final.states[pick]
            # the vehicle is sent what the model applied: the yaw rate within the yaw authority
            controls = applied_controls(best_u[pick], states, oc.turn_speed)
            total = final.total[pick]
            terms = {k: v[pick] for k, v in final.terms.items()}
            info = final.info_per_agent[pick]
            risk = final.risk[pick]
            violation = viol[pick] if viol is not None else torch.zeros(B, dtype=dtype, device=device)

            # NaN and inf survive the sum: one test for the three
            bad = ~torch.isfinite(controls.sum((1, 2)) + states.sum((1, 2)) + total)
            decel = min(cfg.fallback_decel, brake)  # never beyond the control bounds
            if cfg.safety.enabled:
                unsafe = ~torch.isfinite(score.view(B, C * G).amin(1)) & ~bad
                controls, states, intervened, ok, margin = self._safety_fallback(
                    scene, controls, states, unsafe, row_ok[pick], row_margin[pick], decel, brake)
                bad = bad & ~intervened
            else:
                intervened = torch.zeros(B, dtype=torch.bool, device=device)
                rejected = torch.zeros(B, dtype=torch.long, device=device)
                ok = torch.ones(B, dtype=torch.bool, device=device)
                margin = torch.full((B,), math.inf, dtype=dtype, device=device)
            if bool(bad.any()):
                fb_u, fb_x = braking_plan(scene.state0, T, oc.dt, decel)
                controls = torch.where(bad[:, None, None], fb_u, controls)
                states = torch.where(bad[:, None, None], fb_x, states)
            hist = history.view(-1, B, C * G).amin(dim=2) if history.numel() else history

        return PlanResult(controls=controls, states=states, diagnostics=PlanDiagnostics(
            terms=terms, total=total, info_per_agent=info, risk=risk, iterations=iters[pick],
            converged=converged[pick], fell_back=bad, chosen=chosen, constraint_violation=violation, history=hist,
            candidate_scores=cand_scores, safety_intervened=intervened, safety_rejected=rejected, safety_ok=ok,
            safety_margin=margin))

    def _safe_scores(self, score: Tensor, states: Tensor, rows: Optional[PreparedScene], aux: dict, B: int,
                     dt: float):
        """The final check of every row, in one call. Returns the scores with the failing
        rows set to inf, ok (R,), margin (R,) and per scene the number of rows that
        failed (B,). The agents' bodies and guarded modes come from the solve's ``aux``
        where it left them (the native solve always does, per scene), else from ``rows``."""
        cfg = self.cfg
        native = resolve(cfg.backend, states.device)
        if "safety_scene" in aux:  # the native solve's: per scene, `per` rows to a scene
            bodies, guarded, per = aux["safety_scene"]
        else:
            per = 1
            bodies = aux.get("safety_bodies")
            if bodies is None:
                bodies = agent_bodies(rows.prediction.means, cfg.safety, dt, native)
            static = aux.get("safety_static")  # the footprint term's, where it ran
            if static is not None:
                guarded = static[1] > 0
            else:
                guarded = guarded_modes(rows.prediction.probs, rows.prediction.mask, cfg.safety.prob_floor)
        res = check_bodies(states, bodies, guarded, cfg.safety, -cfg.accel_bounds[0], dt, native, per)
        failed = ~res.ok
        return score.masked_fill(failed, math.inf), res.ok, res.min_margin, failed.view(B, -1).sum(1)

    def _safety_fallback(self, scene: PreparedScene, controls: Tensor, states: Tensor, unsafe: Tensor,
                         ok: Tensor, margin: Tensor, decel: float, brake: float):
        """Where no solved plan passed the check (``unsafe`` (B,)), the escape of
        :func:`escape_plan`. Returns controls, states, intervened (B,), ok (B,), margin (B,)
        of what is returned."""
        if not bool(unsafe.any()):
            return controls, states, unsafe, ok, margin
        cfg = self.cfg
        idx = torch.nonzero(unsafe).flatten()
        p = scene.prediction
        esc = escape_plan(scene.state0[idx], GaussianMixture(p.means[idx], p.covs[idx], p.probs[idx], p.mask[idx]),
                          cfg.safety, fallback_accels(decel, brake, cfg.accel_bounds[1]), brake, scene.cfg.dt,
                          road_heading=scene.reference[idx, 0, 2], yaw_bounds=cfg.yaw_rate_bounds,
                          turn_speed=scene.cfg.turn_speed)
        controls, states, ok, margin = controls.clone(), states.clone(), ok.clone(), margin.clone()
        controls[idx], states[idx], ok[idx], margin[idx] = esc.controls, esc.states, esc.ok, esc.margin
        return controls, states, unsafe, ok, margin

    # ------------------------------------------------------------------ solver

    def _eager_step(self, rows: PreparedScene, z: Tensor, m: Tensor, v: Tensor, step: Tensor, bounds: Tensor,
                    aux: dict):
        """One Adam iteration for all rows, by autograd (the reference path).

        Returns the updated (z, m, v), the objective f (R,) and controls u at the
        *incoming* z, and whether f and its gradient are finite (R,).
        """
        zg = z.detach().requires_grad_(True)
        u = squash(zg, bounds)
        f = self.objective(rows, u, aux).total
        (grad,) = torch.autograd.grad(f.sum(), zg)
        with torch.no_grad():
            return _adam_update(z, m, v, grad, f.detach(), u.detach(), step, self.cfg.lr, self.cfg.betas)

    def _compiled_step(self):
        """The same iteration as :meth:`_eager_step`, through torch.func and torch.compile.

        Compiled once per input shape (about 20 s on 2 CPU cores) and cached on the
        planner; worthwhile for small batches, where eager torch is bound by per-op
        overhead. See docs/performance.md.
        """
        if getattr(self, "_compiled", None) is None:
            def step(rows, z, m, v, step, bounds, aux):
                def loss(zz):
                    total = self.objective(rows, squash(zz, bounds), aux).total
                    return total.sum(), total

                grad, (_, f) = torch.func.grad_and_value(loss, has_aux=True)(z)
                return _adam_update(z, m, v, grad, f, squash(z, bounds), step, self.cfg.lr, self.cfg.betas)

            self._compiled = torch.compile(step, dynamic=False)
        return self._compiled

    def _chance_margins(self, rows: PreparedScene, u: Tensor, aux: dict) -> Tensor:
        from ..chance import chance_margins
        from ..dynamics import rollout

        p = rows.prediction
        states = rollout(rows.state0, u, rows.cfg.dt, turn_speed=rows.cfg.turn_speed)[:, 1:]
        c = self.cfg.chance
        return chance_margins(states[..., :2], p.means, p.covs, p.probs, rows.mask, c.epsilon, c.r_safe,
                              ego_heading=states[..., 2], circles=c.circles, length=c.length,
                              width=c.width, agents=aux.get("chance_agents"), cov=aux.get("chance_cov"))

    def _solve(self, rows: PreparedScene, u0: Tensor, bounds: Tensor):
        """Adam on z for every row; returns best controls (R, T, 2), best objective (R,),
        iterations (R,), converged (R,), history (iterations, R), aux."""
        cfg = self.cfg
        R = u0.shape[0]
        z = unsquash(u0, bounds).detach()
        m = torch.zeros_like(z)
        v = torch.zeros_like(z)
        best_f = torch.full((R,), math.inf, dtype=z.dtype, device=z.device)
        best_u = u0.clone()
        prev_f = torch.full_like(best_f, math.inf)
        stall = torch.zeros(R, dtype=torch.long, device=z.device)
        active = torch.ones(R, dtype=torch.bool, device=z.device)
        iters = torch.zeros(R, dtype=torch.long, device=z.device)
        aux: dict = {}
        if cfg.safety.enabled:  # the agents' bodies do not depend on the plan: once per solve
            aux["safety_bodies"] = agent_bodies(rows.prediction.means, cfg.safety, rows.cfg.dt,
                                                resolve(cfg.backend, z.device))
        chance = cfg.name == "cc_mpc"
        if chance:  # what the chance constraints read of the agents does not depend on the plan: once per solve
            from ..chance import agent_circles, covariance_entries

            c = cfg.chance
            aux["chance_cov"] = covariance_entries(rows.prediction.covs)
            if c.circles > 1:
                aux["chance_agents"] = agent_circles(rows.prediction.means, c.circles, c.length, c.width, c.r_safe)
        history = []
        step_fn = self._compiled_step() if cfg.compile else self._eager_step
        ch = centre_half(bounds)  # once, not per iteration
        for it in range(cfg.iterations):
            z_new, m_new, v_new, f, u, finite = step_fn(rows, z, m, v, torch.tensor(float(it + 1), dtype=z.dtype),
                                                         ch, aux)
            with torch.no_grad():
                better = finite & (f < best_f)
                best_f = torch.where(better, f, best_f)
                best_u = torch.where(better[:, None, None], u, best_u)
                history.append(best_f.clone())
                # convergence: relative decrease below tol for `patience` iterations
                rel = (prev_f - f) / prev_f.abs().clamp_min(1.0)
                # a frozen row keeps its count: converged says it stopped on the tolerance
                stall = torch.where(active, torch.where(rel.abs() < cfg.tol, stall + 1, torch.zeros_like(stall)), stall)
                prev_f = f
                iters = iters + active.long()
                active = active & (stall < cfg.patience) & finite
                # frozen rows keep their iterate and Adam state
                act = active[:, None, None]
                m = torch.where(act, m_new, m)
                v = torch.where(act, v_new, v)
                z = torch.where(act, z_new, z)
                if chance and (it + 1) % cfg.chance.multiplier_every == 0:
                    # the rows still iterating: a frozen row keeps its multipliers and best iterate
                    g_c = self._chance_margins(rows, u, aux)
                    lam = aux.get("multipliers", torch.zeros_like(g_c))
                    aux["multipliers"] = torch.where(active[:, None, None, None],
                                                     torch.relu(lam - cfg.chance.penalty * g_c), lam)
                    # the objective changed: restart best-iterate tracking under it
                    best_f = torch.where(active, math.inf, best_f)
                    prev_f = torch.where(active, math.inf, prev_f)
                    stall = torch.where(active, 0, stall)
                if not bool(active.any()):
                    break
        converged = stall >= cfg.patience
        hist = torch.stack(history) if history else torch.zeros(0, R, dtype=z.dtype, device=z.device)
        # evaluate the final iterate too (the last update was never scored)
        with torch.no_grad():
            u_last = squash(z, bounds)
            f_last = self.objective(rows, u_last, aux).total
            better = torch.isfinite(f_last) & (f_last < best_f)
            best_u = torch.where(better[:, None, None], u_last, best_u)
            best_f = torch.where(better, f_last, best_f)
        return best_u, best_f, iters, converged, hist, aux



def _adam_update(z: Tensor, m: Tensor, v: Tensor, grad: Tensor, f: Tensor, u: Tensor, step: Tensor, lr: float,
                 betas: tuple[float, float]):
    """Adam with bias correction, decay rates ``betas``; rows whose f or gradient is non-finite
    get a zero step. Shapes: z, m, v, grad, u (R, T, 2); f (R,); step a 0-d tensor (iteration number)."""
    b1, b2 = betas
    finite = torch.isfinite(f) & torch.isfinite(grad).flatten(1).all(1)
    g = torch.where(finite[:, None, None], grad, torch.zeros_like(grad))
    m_new = b1 * m + (1 - b1) * g
    v_new = b2 * v + (1 - b2) * g * g
    m_hat = m_new / (1 - b1**step)
    v_hat = v_new / (1 - b2**step)
    z_new = z - lr * m_hat / (v_hat.sqrt() + _EPS)
    return z_new, m_new, v_new, f, u, finite
