"""Fused kernels with hand-derived gradients for the planner's inner loop.

The safety barrier and the information gain are the two costliest terms of the
objective (their tensors are (B, N, K, T) and (B, N, K, M)). Written as plain
torch they are correct and differentiable (``barrier.py``, ``risk.py``,
``information.py`` — the references the tests compare against), but autograd
then keeps and revisits every intermediate. These ``torch.autograd.Function``s
compute the same values and return the analytic gradient with a handful of
passes. ``tests/test_fused.py`` checks values and gradients against the
reference implementations and with ``torch.autograd.gradcheck``.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


class SafetyBarrier(torch.autograd.Function):
    """Σ_{n,k,t} mask · softplus(-β (|x - μ|_P - L r)),  r = p (1 + exp(-α W)).

    Inputs:
        ego_pos (B, T, 2) — the only input that gets a gradient;
        risk_pos (B, T, 2) or None — where the ego's Gaussian is centred for the
            risk (None: at ego_pos, so the risk depends on the plan);
        means (B, N, K, T, 2), prec (B, N, K, T, 2, 2), bures2 (B, N, K, T),
        probs (B, N, K), mask (B, N) bool; alpha, L, beta floats.
    Outputs:
        cost (B,), risk (B, N, K, T) (not differentiable).
    """

    # forward / setup_context (not forward(ctx, ...)) so that torch.func transforms,
    # used by the compiled planner step, accept it; the intermediates the backward
    # needs leave forward as extra non-differentiable outputs.
    @staticmethod
    def forward(ego_pos, risk_pos, means, prec, bures2, probs, mask, alpha, L, beta):
        d = ego_pos[:, None, None] - means  # (B, N, K, T, 2)
        dx, dy = d[..., 0], d[..., 1]
        pxx, pxy, pyy = prec[..., 0, 0], 0.5 * (prec[..., 0, 1] + prec[..., 1, 0]), prec[..., 1, 1]
        Pdx = pxx * dx + pxy * dy
        Pdy = pxy * dx + pyy * dy
        m2 = dx * Pdx + dy * Pdy
        m = m2.clamp_min(0).sqrt()
        if risk_pos is None:
            dr = d
            dr2 = dx * dx + dy * dy
        else:
            dr = risk_pos[:, None, None] - means
            dr2 = (dr * dr).sum(-1)
        w2 = dr2 + bures2
        W = w2.clamp_min(0).sqrt()
        e = torch.exp(-alpha * W)
        p = probs[..., None]
        risk = p * (1.0 + e)
        q = m - L * risk
        fmask = mask[:, :, None, None].to(q.dtype)
        cost = (torch.nn.functional.softplus(-beta * q) * fmask).sum(dim=(1, 2, 3))
        return cost, risk, q, m, W, e, fmask, d, Pdx, Pdy

    @staticmethod
    def setup_context(ctx, inputs, output):
        ego_pos, risk_pos, means, prec, bures2, probs, mask, alpha, L, beta = inputs
        cost, risk, q, m, W, e, fmask, d, Pdx, Pdy = output
        ctx.mark_non_differentiable(risk, q, m, W, e, fmask, d, Pdx, Pdy)
        ctx.save_for_backward(q, m, W, e, probs, fmask, d, Pdx, Pdy)
        ctx.consts = (alpha, L, beta, risk_pos is None)

    @staticmethod
    def backward(ctx, g_cost, *unused):
        q, m, W, e, probs, fmask, d, Pdx, Pdy = ctx.saved_tensors
        p = probs[..., None]
        alpha, L, beta, risk_on_plan = ctx.consts
        # d softplus(-β q)/dq = -β σ(-β q); masked, and scaled by the incoming gradient
        s = -beta * torch.sigmoid(-beta * q) * fmask * g_cost[:, None, None, None]
        # d|d|_P / dp = P d / |d|_P  (zero at d = 0, the kink)
        inv_m = torch.where(m > 0, 1.0 / torch.where(m > 0, m, torch.ones_like(m)), torch.zeros_like(m))
        gx = Pdx * inv_m
        gy = Pdy * inv_m
        if risk_on_plan:
            # q = m - L r, dr/dp = -α p e d / W
            k = L * alpha * p * e * torch.where(W > 0, 1.0 / torch.where(W > 0, W, torch.ones_like(W)),
                                                torch.zeros_like(W))
            gx = gx + k * d[..., 0]
            gy = gy + k * d[..., 1]
        grad = torch.stack([(s * gx).sum(dim=(1, 2)), (s * gy).sum(dim=(1, 2))], dim=-1)  # (B, T, 2)
        return grad, None, None, None, None, None, None, None, None, None


class ParticleKL(torch.autograd.Function):
    """KL(b || b'_k) per mode for logits ℓ_km = s_km + c_m d_k (layout (B, N, K, M)).

        KL_k = LSE_m(lw_m + ℓ_km - L_m) - (S_k + C̄ d_k - Σ_m w_m L_m),   L_m = LSE_k ℓ_km,

    with S_k = Σ_m w_m s_km, C̄ = Σ_m w_m c_m precomputed (see scene.py).

    Inputs: dist d (B, N, K) — the only input that gets a gradient; static_logits
    s (B, N, K, M); phi c (B, N, 1, M); log_weights lw (B, N, M) normalised;
    S (B, N, K); C̄ (B, N, 1). Output: KL (B, N, K).

    Gradient (π_km = softmax_k ℓ_km, q_km = w_m π_km / Z_k the posterior weights):
        ∂/∂d_j Σ_k g_k KL_k = g_j (Σ_m q_jm c_m - C̄) - Σ_m c_m π_jm (Σ_k g_k q_km - w_m Σ_k g_k)
    """

    @staticmethod
    def forward(dist, static_logits, phi, log_weights, S, Cbar):
        logits = torch.addcmul(static_logits, phi, dist[..., None])
        L = torch.logsumexp(logits, dim=-2, keepdim=True)  # (B, N, 1, M)
        log_pi = logits - L
        post = log_pi + log_weights[:, :, None, :]
        log_z = torch.logsumexp(post, dim=-1)  # (B, N, K)
        w = log_weights.exp()
        kl = log_z - (S + Cbar * dist - (w[:, :, None, :] * L).sum(-1))
        q = torch.exp(post - log_z[..., None])
        pi = log_pi.exp()
        return kl, pi, q

    @staticmethod
    def setup_context(ctx, inputs, output):
        dist, static_logits, phi, log_weights, S, Cbar = inputs
        kl, pi, q = output
        ctx.mark_non_differentiable(pi, q)
        ctx.save_for_backward(pi, q, phi, log_weights.exp(), Cbar)

    @staticmethod
    def backward(ctx, g, *unused):
        pi, q, phi, w, Cbar = ctx.saved_tensors
        a = (q * phi).sum(-1)  # Σ_m q_jm c_m                (B, N, K)
        G = (g[..., None] * q).sum(-2)  # Σ_k g_k q_km        (B, N, M)
        inner = (G - w * g.sum(-1, keepdim=True))[:, :, None, :] * phi  # c_m (G_m - w_m Σ_k g_k)  (B, N, 1, M)
        grad = g * (a - Cbar) - (pi * inner).sum(-1)
        return grad, None, None, None, None, None


def _barrier_and_slope(g: Tensor, c0: float) -> tuple[Tensor, Tensor]:
    """:func:`torchprobe.safety.layer.barrier` and its derivative, elementwise."""
    g0 = 0.1 * c0
    gg = g.clamp(g0, c0)
    q = c0 / gg - 1.0
    f0, f1 = (c0 / g0 - 1.0) ** 2, -2.0 * (c0 / g0 - 1.0) * c0 / g0**2
    f2 = 2.0 * c0**2 / g0**4 + 4.0 * (c0 / g0 - 1.0) * c0 / g0**3
    b = (g0 - g).clamp_min(0.0)
    below = g < g0
    val = torch.where(below, f0 - f1 * b + 0.5 * f2 * b * b, q * q)
    slope = torch.where(below, f1 - f2 * b, -2.0 * q * c0 / (gg * gg))
    far = g >= c0
    return val.masked_fill(far, 0.0), slope.masked_fill(far, 0.0)


class FootprintBarrier(torch.autograd.Function):
    """The safety layer's footprint cost (costs/footprint.py) with its analytic gradient.

        cost = Σ_{n,k} guarded · [Σ_t f(g_t) + Σ_{s ∈ RSS steps} ahead · f(h_s)]

    with f the barrier of :func:`torchprobe.safety.layer.barrier`, g the cover-to-
    cover margins of :func:`~torchprobe.safety.layer.footprint_margins` and h the RSS
    margins of :func:`~torchprobe.safety.layer.rss_margins` (reference: those plain-
    torch functions; tests/test_fused.py compares values and gradients).

    Inputs:
        ego (B, T, 4) the plan's states at t = 1..T — the only input with a gradient;
        middle, tangent (2, B, N, K, T) the modes' positions and unit headings, screen2
        (B, N, K, T) the squared centre distance below which an entry can cost
        anything (-1 where not guarded), extra (B, N, K, T) the agents' covers' growth;
        guarded (B, N, K) float 0/1; at (B, N, K, S, 2), velocity (B, N, K, S, 2) the
        modes at the RSS steps ``steps`` (a tuple of S step indices, or () for none);
        offsets (C,) the cover circles along a body; consts: radius sum 2r, clearance,
        width + lateral margin, body length, b_min, b_max, dt, the first step at which a
        follower is not guarded, and the cos of the heading difference it may have.
    Output: cost (B,).

    Entries with a margin beyond the clearance cost nothing and get no gradient: the
    kernel screens them out on the centres' distance and pairs the circles only of
    the few left (packed), which makes it a handful of passes over (B, N, K, T).
    """

    @staticmethod
    def forward(ego, middle, tangent, screen2, extra, guarded, at, velocity, offsets, steps, consts):
        two_r, c0, lat_lim, length, brake, lead_brake, dt, first_free, follower_cos = consts
        B, T = ego.shape[:2]
        x, y, th = ego[..., 0], ego[..., 1], ego[..., 2]
        cs, sn = torch.cos(th), torch.sin(th)
        # screen on the centres: an entry whose centres are farther apart than the
        # covers' reach plus the clearance (screen2, squared; -1 where not guarded)
        # cannot cost anything, so only the others are packed and paired
        dx = x[:, None, None] - middle[0]  # (B, N, K, T)
        dy = y[:, None, None] - middle[1]
        flat = (torch.addcmul(dx * dx, dy, dy) < screen2).reshape(-1).nonzero().squeeze(1)  # (P,)
        cost = ego.new_zeros(B)
        grad = torch.zeros_like(ego)
        if flat.numel():
            NKT = dx[0].numel()
            b_i = torch.div(flat, NKT, rounding_mode="floor")
            bt = b_i * T + flat % T  # into (B * T)
            # index_select, not advanced indexing: the latter measured several times slower
            c_p, s_p = cs.reshape(-1).index_select(0, bt), sn.reshape(-1).index_select(0, bt)
            dx_p, dy_p = dx.reshape(-1).index_select(0, flat), dy.reshape(-1).index_select(0, flat)
            tx_p, ty_p = tangent[0].reshape(-1).index_select(0, flat), tangent[1].reshape(-1).index_select(0, flat)
            # every ego circle (i) against every agent circle (j) at once: (P, C, C), the closest pair binds
            ex = dx_p[:, None] + offsets * c_p[:, None]  # (P, C)
            ey = dy_p[:, None] + offsets * s_p[:, None]
            ddx = (ex[:, :, None] - offsets * tx_p[:, None, None]).flatten(1)  # (P, C * C)
            ddy = (ey[:, :, None] - offsets * ty_p[:, None, None]).flatten(1)
            d2, j = (ddx * ddx + ddy * ddy).min(1)
            bx, by = ddx.gather(1, j[:, None])[:, 0], ddy.gather(1, j[:, None])[:, 0]
            bo = offsets[torch.div(j, offsets.shape[0], rounding_mode="floor")]
            dist = d2.clamp_min(1e-12).sqrt()
            g = dist - two_r - extra.reshape(-1).index_select(0, flat)
            f, fp = _barrier_and_slope(g, c0)
            w = guarded.reshape(-1).index_select(0, torch.div(flat, T, rounding_mode="floor"))
            # a follower past its response time is not guarded (safety/layer.py follower_entries)
            free = ((dx_p * c_p + dy_p * s_p) > 0) & ((tx_p * c_p + ty_p * s_p) > follower_cos) \
                & (flat % T >= first_free)
            w = w.masked_fill(free, 0.0)
            cost = cost.index_add(0, b_i, f * w)
            # dg/de: the unit vector of the binding pair, scaled by the barrier's slope; de/dθ = o (-sin, cos)
            scale = fp * w / dist
            sx, sy = scale * bx, scale * by
            g_p = torch.stack([sx, sy, bo * (sy * c_p - sx * s_p), torch.zeros_like(sx)], -1)
            grad = grad.view(B * T, 4).index_add(0, bt, g_p).view(B, T, 4)
        if steps:
            er = ego[:, list(steps)]  # (B, S, 4)
            c, s = torch.cos(er[..., 2])[:, None, None], torch.sin(er[..., 2])[:, None, None]
            d = at - er[:, None, None, :, :2]
            lon = c * d[..., 0] + s * d[..., 1]
            lat = -s * d[..., 0] + c * d[..., 1]
            ahead = (lon > 0) & (lat.abs() < lat_lim) & (guarded[..., None] > 0)
            if not (_functorch_active() or bool(ahead.any())):
                return cost, grad
            ahead = ahead.to(ego.dtype)
            v_e = er[..., 3].clamp_min(0.0)[:, None, None]
            vf_raw = c * velocity[..., 0] + s * velocity[..., 1]
            v_f = vf_raw.clamp_min(0.0)
            dmin_raw = v_e * v_e / (2.0 * brake) + dt * v_e - v_f * v_f / (2.0 * lead_brake)
            h = lon - length - dmin_raw.clamp_min(0.0)
            fh, fph = _barrier_and_slope(h, c0)
            cost = cost + (fh * ahead).sum(dim=(1, 2, 3))
            k = fph * ahead  # (B, N, K, S)
            on = (dmin_raw > 0).to(ego.dtype)
            dvf_dth = (-s * velocity[..., 0] + c * velocity[..., 1]) * (vf_raw > 0).to(ego.dtype)
            g_x = (-k * c).sum(dim=(1, 2))  # dlon/dpos = -(cos, sin)
            g_y = (-k * s).sum(dim=(1, 2))
            g_th = (k * (lat + on * v_f / lead_brake * dvf_dth)).sum(dim=(1, 2))
            g_v = (-k * on * (v_e / brake + dt) * (v_e > 0).to(ego.dtype)).sum(dim=(1, 2))
            extra_grad = torch.stack([g_x, g_y, g_th, g_v], -1)  # (B, S, 4)
            grad = grad.index_add(1, torch.tensor([t % ego.shape[1] for t in steps], device=ego.device), extra_grad)
        return cost, grad

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.mark_non_differentiable(output[1])
        ctx.save_for_backward(output[1])

    @staticmethod
    def backward(ctx, g_cost, *unused):
        (grad,) = ctx.saved_tensors
        return g_cost[:, None, None] * grad, None, None, None, None, None, None, None, None, None, None


def _ctx_style(fn: type) -> type:
    """The same Function in the ctx-style API. Used outside torch.func transforms
    because ``Function.apply`` with ``setup_context`` re-binds the arguments through
    ``inspect.signature`` on every call (~0.3 ms), which the overhead-bound
    single-scene solve feels."""

    def forward(ctx, *inputs):
        out = fn.forward(*inputs)
        fn.setup_context(ctx, inputs, out)
        return out

    return type(f"_{fn.__name__}Eager", (torch.autograd.Function,),
                {"forward": staticmethod(forward), "backward": staticmethod(fn.backward)})


class _NativeFootprintBarrier(torch.autograd.Function):
    """:class:`FootprintBarrier` with its forward in C++ (``torch.ops.torchprobe.footprint_barrier``,
    torchprobe/native/footprint.cpp): the same cost and gradient in one pass."""

    @staticmethod
    def forward(ctx, ego, middle, tangent, screen2, extra, guarded, at, velocity, offsets, steps, consts):
        two_r, c0, lat_lim, length, brake, lead_brake, dt, first_free, follower_cos = consts
        cost, grad = torch.ops.torchprobe.footprint_barrier(
            ego.detach(), middle, tangent, screen2, extra, guarded, at, velocity, offsets, steps,
            (two_r, c0, lat_lim, length, brake, lead_brake, dt, follower_cos), first_free)
        ctx.mark_non_differentiable(grad)
        ctx.save_for_backward(grad)
        return cost, grad

    backward = FootprintBarrier.backward


class _NativeSafetyBarrier(torch.autograd.Function):
    """:class:`SafetyBarrier` in C++ (``torch.ops.torchprobe.soft_barrier``, torchprobe/native/
    objective.cpp): cost, risk and the cost's gradient in one pass; the backward scales it."""

    @staticmethod
    def forward(ctx, ego_pos, risk_pos, means, prec, bures2, probs, mask, alpha, L, beta):
        cost, risk, grad = torch.ops.torchprobe.soft_barrier(
            ego_pos.detach(), None if risk_pos is None else risk_pos.detach(), means, prec, bures2, probs, mask,
            float(alpha), float(L), float(beta))
        ctx.mark_non_differentiable(risk)
        ctx.save_for_backward(grad)
        return cost, risk

    @staticmethod
    def backward(ctx, g_cost, *unused):
        (grad,) = ctx.saved_tensors
        return g_cost[:, None, None] * grad, None, None, None, None, None, None, None, None, None


class _NativeParticleKL(torch.autograd.Function):
    """:class:`ParticleKL` with its forward in C++ (``torch.ops.torchprobe.particle_kl``): one pass
    over the particles per agent; the same backward."""

    @staticmethod
    def forward(ctx, dist, static_logits, phi, log_weights, S, Cbar):
        kl, pi, q = torch.ops.torchprobe.particle_kl(dist.detach(), static_logits, phi, log_weights, S, Cbar)
        ctx.mark_non_differentiable(pi, q)
        ctx.save_for_backward(pi, q, phi, log_weights.exp(), Cbar)
        return kl, pi, q

    backward = ParticleKL.backward


_SafetyBarrierEager = _ctx_style(SafetyBarrier)
_ParticleKLEager = _ctx_style(ParticleKL)
_FootprintBarrierEager = _ctx_style(FootprintBarrier)


def _functorch_active() -> bool:
    # inside torch.func.grad (the compiled planner step) only the setup_context
    # classes are allowed
    return torch._C._functorch.peek_interpreter_stack() is not None


def safety_barrier(ego_pos, risk_pos, means, prec, bures2, probs, mask, alpha, L, beta,
                   native: bool = False) -> tuple[Tensor, Tensor]:
    """:class:`SafetyBarrier`: returns cost (B,), risk (B, N, K, T); ``native``: in C++
    (as :func:`footprint_barrier`)."""
    fn = SafetyBarrier if _functorch_active() else (_NativeSafetyBarrier if native else _SafetyBarrierEager)
    out = fn.apply(ego_pos, risk_pos, means, prec, bures2, probs, mask, alpha, L, beta)
    return out[0], out[1]


def particle_kl(dist, static_logits, phi, log_weights, S, Cbar, native: bool = False) -> Tensor:
    """:class:`ParticleKL`: returns KL (B, N, K); ``native``: its forward in C++."""
    fn = ParticleKL if _functorch_active() else (_NativeParticleKL if native else _ParticleKLEager)
    return fn.apply(dist, static_logits, phi, log_weights, S, Cbar)[0]


def footprint_barrier(ego, middle, tangent, screen2, extra, guarded, at, velocity, offsets, steps, consts,
                      native: bool = False) -> Tensor:
    """:class:`FootprintBarrier`: returns cost (B,). ``native``: its C++ kernel
    (:mod:`torchprobe.native`, loaded; not inside torch.func transforms, where the
    torch kernel runs)."""
    fn = FootprintBarrier if _functorch_active() else (_NativeFootprintBarrier if native else _FootprintBarrierEager)
    return fn.apply(ego, middle, tangent, screen2, extra, guarded, at, velocity, offsets, steps, consts)[0]
