"""CasADi + IPOPT reference solver for the no-probing objective (DESIGN.md items 1-5, 10-11).

For one scene of a :class:`~torchprobe.scene.PreparedScene` batch it solves, with an
interior-point method and the exact Hessian, the problem the torch planner attacks with
Adam:

    min_u  α1 · utility(x, u) + α2 · safety(x)
    s.t.   x_{t+1} = x_t + dt [v_t cos θ_t, v_t sin θ_t, ω_t, a_t],  x_0 = scene.state0
           v_t >= 0  (t = 1..T),   a_t ∈ accel_bounds,   ω_t ∈ yaw_rate_bounds

with exactly the terms of ``Objective.from_config(cfg)`` at ``cfg.alpha3 = 0`` (the
information term is left out whatever ``scene.cfg.alpha3`` is):

    utility = Σ_{t=1..T} Σ_s q_s (x_t,s - x̄_t,s)²  (heading error wrapped by atan2(sin, cos))
              + Σ_{t=0..T-1} Σ_u r_u u_t,u²
    safety  = Σ_{t,i,k} mask_i · softplus(-β (sqrt(dᵀ P d) - L r_ikt)),   d = p_t - μ_ikt
    r_ikt   = p_ik (1 + exp(-α sqrt(|c_t - μ_ikt|² + bures2_ikt)))

where c_t is the planned position p_t (``cfg.risk.about == 'plan'``) or the reference
position (``'reference'``). Padding agents (mask False) are left out of the NLP.

Dynamics and the speed clamp. torch's :func:`~torchprobe.dynamics.rollout` clamps the
speed at zero step by step (v_{t+1} = max(0, v_t + dt a_t)). That max is not smooth, so
the NLP uses the plain Euler step plus the constraint v_t >= 0; the two agree whenever
the clamp is inactive, which every feasible point of the NLP satisfies. The objective
evaluators below (:func:`no_probing_objective_numpy`) apply the clamp by default, so they
equal torch's objective at *any* controls, feasible or not.

Square roots. torch uses ``safe_sqrt`` (sqrt(max(x, 0)), zero gradient at 0). Here both
square roots (Mahalanobis distance, Wasserstein distance) are sqrt(x + SQRT_EPS) with
SQRT_EPS = 1e-12, smooth everywhere with a finite Hessian. The difference is at most
sqrt(SQRT_EPS) = 1e-6 (σ or m) absolute, attained only at x = 0, and
SQRT_EPS / (2x) relative, i.e. below 1e-6 relative wherever x >= 5e-7 (any separation
above ~1e-3 σ); in practice, at the scenes the tests use, the objective values agree with
torch to ~1e-14 relative.

Softplus is evaluated stably as max(z, 0) + log1p(exp(-|z|)) (exact; torch's
``F.softplus`` returns z itself for z > 20, a difference below 2.1e-9 per term).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal, Optional, Sequence

import numpy as np

from ..scene import PreparedScene

#: epsilon added inside every square root of the NLP (see the module docstring)
SQRT_EPS = 1e-12

_CASADI_MISSING = "casadi is needed for the IPOPT benchmark: pip install 'torchprobe[bench]'"


def _import_casadi():
    try:
        import casadi
    except ImportError as e:  # pragma: no cover - exercised only without casadi
        raise ImportError(_CASADI_MISSING) from e
    return casadi


@dataclass(frozen=True)
class IpoptResult:
    """Outcome of :func:`solve_no_probing_ipopt`.

    Fields:
        controls: (T, 2) [acceleration m/s², yaw rate rad/s] at the solution.
        states: (T+1, 4) their rollout (torch's dynamics, clamp included; inactive at a
            feasible point).
        objective: the no-probing objective at ``controls`` (torch's definition,
            evaluated through the clamped rollout).
        solve_time_s: wall time of the IPOPT call alone [s].
        build_time_s: wall time to build the NLP (expressions, derivatives, solver) [s].
        iterations: IPOPT iterations.
        status: IPOPT's return status, e.g. ``'Solve_Succeeded'``.
        success: True when IPOPT reports success (converged or solved to acceptable level).
    """

    controls: np.ndarray
    states: np.ndarray
    objective: float
    solve_time_s: float
    build_time_s: float
    iterations: int
    status: str
    success: bool


# --------------------------------------------------------------------------- scene data


def _np(t) -> np.ndarray:
    return t.detach().cpu().double().numpy()


@dataclass(frozen=True)
class _SceneData:
    """Scene ``index`` as float64 numpy arrays, padding agents dropped."""

    state0: np.ndarray  # (4,)
    reference: np.ndarray  # (T+1, 4)
    means: np.ndarray  # (N', K, T, 2), real agents only
    prec: np.ndarray  # (N', K, T, 2, 2)
    bures2: np.ndarray  # (N', K, T)
    probs: np.ndarray  # (N', K)
    q: np.ndarray  # (4,)
    r: np.ndarray  # (2,)
    frame: str  # utility position-error frame ("world" / "reference")
    dt: float
    alpha1: float
    alpha2: float
    L: float
    beta: float
    risk_alpha: float
    about: str
    turn_speed: float  # [m/s] the yaw authority's (torchprobe.dynamics); 0: none

    @property
    def horizon(self) -> int:
        return self.reference.shape[0] - 1


def _scene_data(scene: PreparedScene, index: int) -> _SceneData:
    B = scene.batch_size
    if not -B <= index < B:
        raise IndexError(f"index: scene {index} out of range for a batch of {B}")
    cfg = scene.cfg
    keep = _np(scene.mask[index]).astype(bool)
    p = scene.prediction
    return _SceneData(
        state0=_np(scene.state0[index]),
        reference=_np(scene.reference[index]),
        means=_np(p.means[index])[keep],
        prec=_np(scene.prec[index])[keep],
        bures2=_np(scene.bures2[index])[keep],
        probs=_np(p.probs[index])[keep],
        q=_np(scene.q),
        r=_np(scene.r),
        frame=cfg.utility.frame,
        dt=float(cfg.dt),
        alpha1=float(cfg.alpha1),
        alpha2=float(cfg.alpha2),
        L=float(cfg.barrier.L),
        beta=float(cfg.barrier.beta),
        risk_alpha=float(cfg.risk.alpha),
        about=cfg.risk.about,
        turn_speed=float(cfg.turn_speed),
    )


# --------------------------------------------------------------------------- casadi expressions


def _applied_yaw(ca, x, u, turn_speed: float):
    """The yaw rate applied from state x at the commanded u (torchprobe.dynamics.yaw_authority)."""
    if turn_speed <= 0:
        return u[1]
    return u[1] * ca.fmin(ca.fmax(x[3], 0.0) / turn_speed, 1.0)


def _step(ca, x, u, dt: float, clamp_speed: bool, turn_speed: float):
    """One Euler step of DESIGN.md item 1; x (4,), u (2,) casadi column vectors."""
    v_next = x[3] + dt * u[0]
    if clamp_speed:
        v_next = ca.fmax(v_next, 0.0)
    return ca.vertcat(x[0] + dt * x[3] * ca.cos(x[2]), x[1] + dt * x[3] * ca.sin(x[2]),
                      x[2] + dt * _applied_yaw(ca, x, u, turn_speed), v_next)


def _rollout(ca, d: _SceneData, U, clamp_speed: bool) -> list:
    """States x_0..x_T (list of (4,) expressions) from controls U (T, 2)."""
    xs = [ca.DM(d.state0)]
    for t in range(d.horizon):
        xs.append(_step(ca, xs[-1], U[t, :].T, d.dt, clamp_speed, d.turn_speed))
    return xs


def _softplus(ca, z):
    return ca.fmax(z, 0.0) + ca.log1p(ca.exp(-ca.fabs(z)))


def _objective_expr(ca, d: _SceneData, xs: Sequence, us: Sequence):
    """α1 utility + α2 safety from states xs[0..T] and controls us[0..T-1] (casadi (4,), (2,)).

    Vectorised over (agent, mode, step) so that building the expression costs a few
    casadi calls rather than one Python call per scalar.
    """
    T = d.horizon
    X = ca.horzcat(*xs[1:]).T  # (T, 4) states at t = 1..T
    # (T, 2) the controls applied: the control cost is on the yaw rate the model turns at
    U = ca.horzcat(*[ca.vertcat(u[0], _applied_yaw(ca, x, u, d.turn_speed)) for x, u in zip(xs[:-1], us)]).T
    J = 0
    if d.alpha1 != 0.0:
        E = X - ca.DM(d.reference[1:])
        e_th = ca.atan2(ca.sin(E[:, 2]), ca.cos(E[:, 2]))
        e_al, e_ac = E[:, 0], E[:, 1]
        if d.frame == "reference":  # along / across the reference heading, as torchprobe.tracking
            c, s = ca.DM(np.cos(d.reference[1:, 2])), ca.DM(np.sin(d.reference[1:, 2]))
            e_al, e_ac = c * E[:, 0] + s * E[:, 1], -s * E[:, 0] + c * E[:, 1]
        util = (d.q[0] * ca.sumsqr(e_al) + d.q[1] * ca.sumsqr(e_ac) + d.q[2] * ca.sumsqr(e_th)
                + d.q[3] * ca.sumsqr(E[:, 3]) + d.r[0] * ca.sumsqr(U[:, 0]) + d.r[1] * ca.sumsqr(U[:, 1]))
        J += d.alpha1 * util
    n_agents, n_modes = d.means.shape[:2]
    if d.alpha2 != 0.0 and n_agents > 0:
        reps = n_agents * n_modes  # flat index (i * K + k) * T + t
        px, py = ca.repmat(X[:, 0], reps, 1), ca.repmat(X[:, 1], reps, 1)
        if d.about == "plan":
            cx, cy = px, py
        else:
            cx = ca.DM(np.tile(d.reference[1:, 0], reps))
            cy = ca.DM(np.tile(d.reference[1:, 1], reps))
        mx, my = ca.DM(d.means[..., 0].reshape(-1)), ca.DM(d.means[..., 1].reshape(-1))
        p00 = ca.DM(d.prec[..., 0, 0].reshape(-1))
        p01 = ca.DM((d.prec[..., 0, 1] + d.prec[..., 1, 0]).reshape(-1))
        p11 = ca.DM(d.prec[..., 1, 1].reshape(-1))
        bures2 = ca.DM(d.bures2.reshape(-1))
        probs = ca.DM(np.repeat(d.probs.reshape(-1), T))
        dx, dy = px - mx, py - my
        maha2 = p00 * dx * dx + p01 * dx * dy + p11 * dy * dy
        w = ca.sqrt((cx - mx) ** 2 + (cy - my) ** 2 + bures2 + SQRT_EPS)
        risk = probs * (1.0 + ca.exp(-d.risk_alpha * w))
        qv = ca.sqrt(maha2 + SQRT_EPS) - d.L * risk
        J += d.alpha2 * ca.sum1(_softplus(ca, -d.beta * qv))
    return J


def no_probing_objective_function(scene: PreparedScene, index: int = 0, clamp_speed: bool = True):
    """casadi Function ``J(U)``, U a (T, 2) matrix, of the no-probing objective of scene ``index``.

    The states come from the rollout of U (with torch's step-by-step speed clamp when
    ``clamp_speed``), so the value equals ``Objective.from_config(cfg)(scene, u).total``
    with ``cfg.alpha3 = 0``, up to the square-root epsilon (module docstring).
    """
    ca = _import_casadi()
    return _objective_function(ca, _scene_data(scene, index), clamp_speed)


def _objective_function(ca, d: _SceneData, clamp_speed: bool):
    U = ca.SX.sym("U", d.horizon, 2)
    xs = _rollout(ca, d, U, clamp_speed)
    us = [U[t, :].T for t in range(d.horizon)]
    return ca.Function("no_probing_objective", [U], [_objective_expr(ca, d, xs, us)], ["U"], ["J"])


def no_probing_objective_numpy(scene: PreparedScene, index: int, controls_np: np.ndarray,
                               clamp_speed: bool = True):
    """The no-probing objective of scene ``index`` at ``controls_np``.

    Args:
        controls_np: (T, 2), or (n, T, 2) for n control sequences at once.
    Returns:
        float for (T, 2) input, else an (n,) float64 array.
    """
    u = np.asarray(controls_np, dtype=np.float64)
    f = no_probing_objective_function(scene, index, clamp_speed)
    if u.ndim == 2:
        return float(f(u))
    if u.ndim != 3:
        raise ValueError(f"controls_np: expected shape (T, 2) or (n, T, 2), got {u.shape}")
    fm = f.map(u.shape[0])
    return np.asarray(fm(np.concatenate(list(u), axis=1))).reshape(-1)


# --------------------------------------------------------------------------- the NLP


def _rollout_np(state0: np.ndarray, controls: np.ndarray, dt: float, turn_speed: float) -> np.ndarray:
    """(T+1, 4) states, torch's dynamics with the speed clamp."""
    xs = [np.asarray(state0, dtype=np.float64)]
    for a, w in controls:
        x, y, th, v = xs[-1]
        s = min(max(v, 0.0) / turn_speed, 1.0) if turn_speed > 0 else 1.0
        xs.append(np.array([x + dt * v * np.cos(th), y + dt * v * np.sin(th), th + dt * w * s,
                            max(v + dt * a, 0.0)]))
    return np.stack(xs)


def solve_no_probing_ipopt(scene: PreparedScene, index: int = 0, accel_bounds=(-5.0, 3.0),
                           yaw_rate_bounds=(-0.5, 0.5), init_controls: Optional[np.ndarray] = None,
                           max_iter: int = 500, tol: float = 1e-9, print_level: int = 0,
                           shooting: Literal["multiple", "single"] = "multiple",
                           ipopt_options: Optional[dict[str, Any]] = None) -> IpoptResult:
    """Solve the no-probing problem of scene ``index`` with IPOPT (exact Hessian).

    Formulation: multiple shooting by default. The decision vector interleaves
    [u_0, x_1, u_1, x_2, ..., u_{T-1}, x_T] (6T variables) with the 4T Euler steps as
    equality constraints. Why: (1) the speed constraint v_t >= 0 becomes a simple
    variable bound instead of a general inequality on a cumulative sum; (2) the
    objective is separable over time and every constraint couples only neighbouring
    steps, so the Hessian of the Lagrangian and the constraint Jacobian are banded
    and IPOPT's sparse factorisation is cheap and well conditioned, whereas single
    shooting composes T steps of cos/sin into a dense 2T x 2T Hessian whose
    curvature grows along the horizon. ``shooting='single'`` (decisions u only,
    v_t >= 0 as T linear inequalities) is kept for comparison; both reach the same
    optimum on the test scenes, multiple shooting about 4x faster (random_scene,
    T = 25, N = K = 3, 2-core CPU: ~11 ms vs ~40 ms per solve, ~0.11 s vs ~0.5 s build).

    Args:
        scene: prepared batch; ``scene.cfg`` gives all weights (alpha3 is ignored).
        index: which scene of the batch.
        accel_bounds, yaw_rate_bounds: (low, high) of a [m/s²] and ω [rad/s].
        init_controls: (T, 2) initial guess, zeros if None (states are initialised by
            its rollout under multiple shooting).
        max_iter, tol, print_level: IPOPT's options of those names.
        ipopt_options: further IPOPT options (without the ``ipopt.`` prefix).
    Returns:
        IpoptResult.
    """
    ca = _import_casadi()
    if shooting not in ("multiple", "single"):
        raise ValueError(f"shooting: expected 'multiple' or 'single', got {shooting!r}")
    a_lo, a_hi = (float(b) for b in accel_bounds)
    w_lo, w_hi = (float(b) for b in yaw_rate_bounds)
    if not (a_lo < a_hi and w_lo < w_hi):
        raise ValueError(f"bounds: expected low < high, got accel {accel_bounds}, yaw rate {yaw_rate_bounds}")

    t_build = time.perf_counter()
    d = _scene_data(scene, index)
    T = d.horizon
    u0 = np.zeros((T, 2)) if init_controls is None else np.asarray(init_controls, dtype=np.float64)
    if u0.shape != (T, 2):
        raise ValueError(f"init_controls: expected shape {(T, 2)}, got {u0.shape}")

    inf = np.inf
    if shooting == "multiple":
        blocks, us, xs, g = [], [], [ca.DM(d.state0)], []
        lbw, ubw, w0 = [], [], []
        x_guess = _rollout_np(d.state0, u0, d.dt, d.turn_speed)
        for t in range(T):
            u = ca.SX.sym(f"u{t}", 2)
            x = ca.SX.sym(f"x{t + 1}", 4)
            blocks += [u, x]
            lbw += [a_lo, w_lo, -inf, -inf, -inf, 0.0]
            ubw += [a_hi, w_hi, inf, inf, inf, inf]
            w0 += list(u0[t]) + list(x_guess[t + 1])
            g.append(x - _step(ca, xs[-1], u, d.dt, False, d.turn_speed))
            us.append(u)
            xs.append(x)
        w = ca.vertcat(*blocks)
        g = ca.vertcat(*g)
        lbg = ubg = np.zeros(4 * T)
        u_index = np.array([[6 * t, 6 * t + 1] for t in range(T)])
    else:
        U = ca.SX.sym("U", T, 2)
        us = [U[t, :].T for t in range(T)]
        xs = _rollout(ca, d, U, clamp_speed=False)
        w = ca.vec(U.T)  # [a_0, ω_0, a_1, ω_1, ...]
        g = ca.vertcat(*[x[3] for x in xs[1:]])
        lbg, ubg = np.zeros(T), np.full(T, inf)
        lbw, ubw = [a_lo, w_lo] * T, [a_hi, w_hi] * T
        w0 = list(u0.reshape(-1))
        u_index = np.arange(2 * T).reshape(T, 2)
    J = _objective_expr(ca, d, xs, us)

    opts = {"print_time": False,
            "ipopt": {"print_level": int(print_level), "sb": "yes", "max_iter": int(max_iter), "tol": float(tol),
                      **(ipopt_options or {})}}
    solver = ca.nlpsol("no_probing", "ipopt", {"x": w, "f": J, "g": g}, opts)
    args = dict(x0=np.asarray(w0), lbx=np.asarray(lbw), ubx=np.asarray(ubw), lbg=lbg, ubg=ubg)
    build_time = time.perf_counter() - t_build

    t_solve = time.perf_counter()
    sol = solver(**args)
    solve_time = time.perf_counter() - t_solve

    stats = solver.stats()
    w_opt = np.asarray(sol["x"]).reshape(-1)
    controls = w_opt[u_index]
    # the bounds are enforced up to IPOPT's bound relaxation; return exactly feasible controls
    controls = np.clip(controls, [a_lo, w_lo], [a_hi, w_hi])
    objective = float(_objective_function(ca, d, clamp_speed=True)(controls))
    return IpoptResult(
        controls=controls,
        states=_rollout_np(d.state0, controls, d.dt, d.turn_speed),
        objective=objective,
        solve_time_s=solve_time,
        build_time_s=build_time,
        iterations=int(stats.get("iter_count", -1)),
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
    )
