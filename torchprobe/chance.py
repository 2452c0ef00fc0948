"""CC-MPC chance constraints made deterministic (DESIGN.md Baselines).

After Ren, Ahn and Kamgarpour (L-CSS 2023): per agent i, mode k and step t,
P(collision) <= ε_k becomes the linearised half-plane

    g = aᵀ (p^e - μ_k) - r_safe - Φ⁻¹(1 - ε_k) |C_k^½ a| >= 0,

with a the unit vector from the mode mean to the ego's nominal position.
Here the nominal position is the current plan iterate (detached), i.e. the
constraint is re-linearised at every solver iteration. Bodies can be covered by
several circles each (:func:`chance_margins`); the half-plane is then taken per
pair of circles.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor

#: Margin given to constraints that do not exist (padding agents, zero-probability modes).
INACTIVE = 1e6


def circle_offsets(circles: int, length: float, dtype=torch.float32, device="cpu") -> Tensor:
    """Centres of ``circles`` equal circles along a body of ``length`` [m]: (C,)
    offsets from the vehicle's centre along its heading (0 for one circle)."""
    j = torch.arange(circles, dtype=dtype, device=device)
    return ((j + 0.5) / circles - 0.5) * length


def _fill_nearest(tangent: Tensor, known: Tensor) -> tuple[Tensor, Tensor]:
    """Unknown entries along the step axis (-2) take the nearest known one
    before them, else the nearest after. tangent (..., T, 2), known (..., T)."""
    T = known.shape[-1]
    t = torch.arange(T, device=known.device).expand_as(known)
    before = torch.where(known, t, torch.full_like(t, -1)).cummax(dim=-1).values
    after = T - 1 - torch.where(known.flip(-1), t, torch.full_like(t, -1)).cummax(dim=-1).values.flip(-1)
    src = torch.where(before >= 0, before, after).clamp(0, T - 1)  # after = T where none follows
    filled = torch.gather(tangent, -2, src[..., None].expand_as(tangent))
    return filled, known.any(-1, keepdim=True).expand_as(known)


#: [m] a path step shorter than this is standing (its heading is taken from elsewhere)
PATH_MIN_STEP = 0.02


def path_headings(means: Tensor, min_step: float = PATH_MIN_STEP) -> tuple[Tensor, Tensor]:
    """Unit tangents of agent mode paths, and where they are known.

    means: (B, N, K, T, 2) -> tangent (B, N, K, T, 2), known (B, N, K, T) bool.
    A step shorter than ``min_step`` [m] (standing) takes the direction of the
    mode's nearest longer step (an agent braking to a stop keeps the heading
    it stopped with); a mode that stands throughout takes that of the agent's
    first mode that moves at that step. Where no mode of the agent moves, the
    heading is unknown (tangent 0).
    """
    if means.shape[-2] > 1:
        step = torch.cat([means[..., 1:2, :] - means[..., 0:1, :], means[..., 1:, :] - means[..., :-1, :]], dim=-2)
    else:
        step = torch.zeros_like(means)
    n = step.norm(dim=-1)
    known = n >= min_step
    tangent = torch.where(known[..., None], step / n.clamp_min(1e-9)[..., None], torch.zeros_like(step))
    tangent, known = _fill_nearest(tangent, known)
    # modes that never move: the first moving mode of the same agent
    first = known.to(torch.int64).argmax(dim=-2, keepdim=True)  # (B, N, 1, T)
    other = torch.gather(tangent, -3, first[..., None].expand(*first.shape, 2)).expand_as(tangent)
    tangent = torch.where(known[..., None], tangent, other)
    known = known | known.any(dim=-2, keepdim=True)
    return torch.where(known[..., None], tangent, torch.zeros_like(tangent)), known


def _margin(diff: Tensor, cov: tuple[Tensor, Tensor, Tensor], z: float) -> Tensor:
    """aᵀ diff - z |C^½ a| with a the detached unit vector of diff: (..., 2) -> (...);
    cov: C's entries (c00, c01, c11), each (...).

    aᵀ diff equals |diff| in value and gradient (d|x|/dx = x/|x| = a), and the
    spread |C^½ a| is constant for the solver, so the distance carries the
    gradient and the spread needs none."""
    dist = torch.sqrt((diff * diff).sum(-1).clamp_min(1e-12))
    with torch.no_grad():
        a0, a1 = diff[..., 0] / dist, diff[..., 1] / dist
        # aᵀ C a written out (an einsum here cost more than the rest)
        quad = a0 * a0 * cov[0] + 2.0 * a0 * a1 * cov[1] + a1 * a1 * cov[2]
        spread = torch.sqrt(quad.clamp_min(0.0))
    return dist - z * spread


def covariance_entries(covs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(c00, c01, c11) of covs (..., 2, 2), each contiguous (...): what :func:`_margin`
    reads, once per circle pair (plan-independent: the solver computes it once per plan)."""
    return tuple(covs[..., i, j].contiguous() for i, j in ((0, 0), (0, 1), (1, 1)))


def agent_circles(means: Tensor, circles: int, length: float, width: float, r_safe: float
                  ) -> tuple[Tensor, Tensor]:
    """Footprint circles of every agent mode (plan-independent: the solver
    computes them once per plan and hands them to :func:`chance_margins`).

    means: (B, N, K, T, 2) -> centres (B, N, K, T, C, 2), extra (B, N, K, T, 1, 1)
    [m], the pair distance added where the heading is unknown (see chance_margins).
    """
    off = circle_offsets(circles, length, means.dtype, means.device)
    tangent, known = path_headings(means)  # 0 where unknown: circles at the centre
    centres = means[..., None, :] + off[:, None] * tangent[..., None, :]
    body = (0.25 * length * length + 0.25 * width * width) ** 0.5
    extra = torch.where(known, 0.0, max(body - 0.5 * r_safe, 0.0)).to(means.dtype)[..., None, None]
    return centres, extra


def chance_margins(ego_pos: Tensor, means: Tensor, covs: Tensor, probs: Tensor, mask: Tensor,
                   epsilon: float, r_safe: float, ego_heading: Tensor | None = None,
                   circles: int = 1, length: float = 5.0, width: float = 2.0,
                   agents: tuple[Tensor, Tensor] | None = None,
                   cov: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """Constraint values g (>= 0 means satisfied).

    With ``circles`` > 1 each body (the ego's and every agent mode's) is covered
    by that many circles along its heading, and g is the smallest margin over
    the circle pairs: a single point per vehicle lets a 5 m car turn its nose
    into the flank of one passing beside it while the centres stay 4.5 m apart
    (measured: CC-MPC's Monte Carlo collisions). An agent mode's heading is its
    path's tangent (:func:`path_headings`); the circles share the mode's
    covariance. An agent whose heading is unknown (no mode moves) gets one
    circle at its centre, and the pair distance grows by what covers its
    whole body, sqrt((length/2)² + (width/2)²) - r_safe/2.

    The risk budget holds per circle pair: the chance that some pair of the
    two bodies comes closer than r_safe is at most C² ε_k (union bound), near
    ε_k in practice as the pairs move together (measured 5.4 % for ε_k = 5 %,
    side by side).

    Args:
        ego_pos: (B, T, 2) plan positions at t = 1..T.
        means: (B, N, K, T, 2); covs: (B, N, K, T, 2, 2); probs: (B, N, K); mask: (B, N).
        epsilon: per-mode violation probability ε_k (the same for every mode,
            so Σ_k p_k ε_k = ε).
        r_safe: least distance [m] between the points (one circle) or circle
            centres of two vehicles.
        ego_heading: (B, T) [rad] the plan's headings (needed for circles > 1).
        circles: circles per body; length, width: body size [m] (the circles are
            spread over the length; the width sizes the cover of an agent whose
            heading is unknown).
        agents: :func:`agent_circles` of ``means`` with the same settings, and
        cov: :func:`covariance_entries` of ``covs``, if already computed (the
            solver calls this every iteration).
    Returns:
        g: (B, N, K, T) in metres; INACTIVE where there is no constraint.
    """
    z = float(torch.special.ndtri(torch.tensor(1.0 - epsilon, dtype=torch.float64)))
    if cov is None:
        cov = covariance_entries(covs)
    if circles > 1:
        if ego_heading is None:
            raise ValueError("chance_margins: ego_heading is needed for circles > 1")
        off = circle_offsets(circles, length, ego_pos.dtype, ego_pos.device)  # (C,)
        ego_dir = torch.stack([torch.cos(ego_heading), torch.sin(ego_heading)], dim=-1)  # (B, T, 2)
        agent_c, extra = agents if agents is not None else agent_circles(means, circles, length, width, r_safe)
        # every ego circle against every agent circle, one (B, N, K, T) pair at a time
        # (measured: 1.5x faster than broadcasting a (..., C, C, 2) difference); the closest pair
        # binds, the first of equal ones (min over a dim: side by side in a lane, front-front and
        # back-back tie exactly, and the gradient goes to one pair, as in the native solve)
        pairs = []
        for i in range(circles):
            ego_i = (ego_pos + off[i] * ego_dir)[:, None, None]  # (B, 1, 1, T, 2)
            for j in range(circles):
                pairs.append(_margin(ego_i - agent_c[..., j, :], cov, z))
        g = torch.stack(pairs).min(dim=0).values - r_safe - extra[..., 0, 0]
    else:
        g = _margin(ego_pos[:, None, None] - means, cov, z) - r_safe
    active = mask[:, :, None, None] & (probs > 0)[..., None]
    return torch.where(active, g, torch.full_like(g, INACTIVE))


def violation(g: Tensor) -> Tensor:
    """Largest constraint violation per scene [m]: max over (N, K, T) of max(0, -g). (B, N, K, T) -> (B,)"""
    return torch.relu(-g).flatten(1).amax(dim=-1) if g.numel() else g.new_zeros(g.shape[0])
