"""Footprint term of the safety layer: the ego's body kept out of every guarded
mode's body along the horizon, and the RSS terminal condition at its end
(:mod:`torchprobe.safety.layer`). Not probability-weighted: a mode above the
floor is a constraint, not a risk to trade.

The agents' bodies are plan-independent: the solver computes them once per solve
and leaves them in ``ev.aux["safety_bodies"]`` (computed here if absent).
"""
from __future__ import annotations

import torch

from ..config import SafetyConfig
from ..fused import footprint_barrier
from ..native import resolve
from ..safety.layer import (FOLLOWER_COS, RSS_STEPS, agent_bodies, barrier, cover_radius, first_free_step,
                            follower_entries, footprint_margins, guarded_modes, rss_margins)
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("footprint")
class FootprintTerm(CostTerm):
    def __init__(self, weight: float, cfg: SafetyConfig | None = None, brake: float = 5.0, backend: str = "auto"):
        super().__init__(weight)
        self.cfg = cfg or SafetyConfig()
        self.brake = float(brake)  # [m/s²] the ego's braking bound, b_min of the terminal condition
        self.backend = backend  # auto | native | torch (torchprobe.native.resolve)

    def value(self, ev: Evaluation):
        static = ev.aux.get("safety_static")
        if static is None:  # plan-independent: once per solve when the solver keeps aux
            static = self._static(ev)
            ev.aux["safety_static"] = static
        bodies, guarded, screen2, offsets, steps, consts, native = static
        return footprint_barrier(ev.states[:, 1:], bodies.middle, bodies.tangent, screen2, bodies.extra,
                                 guarded, bodies.at, bodies.velocity, offsets, steps, consts, native=native)

    def _static(self, ev: Evaluation) -> tuple:
        s = ev.scene
        p = s.prediction
        native = resolve(self.backend, ev.states.device)
        static = footprint_static(p.means, p.probs, s.mask, self.cfg, self.brake, s.cfg.dt, ev.aux.get("safety_bodies"),
                                  native)
        return (*static, native)


def footprint_static(means, probs, mask, cfg: SafetyConfig, brake: float, dt: float, bodies=None,
                     native: bool = False) -> tuple:
    """The footprint term's plan-independent inputs (once per solve): bodies
    (:class:`~torchprobe.safety.layer.AgentBodies`), guarded (B, N, K) float, screen2
    (B, N, K, T), offsets (C,), the RSS steps and the kernel's constants (the
    :class:`~torchprobe.fused.FootprintBarrier` order). means (B, N, K, T, 2);
    ``native``: the bodies (where not given) by the C++ kernel."""
    if bodies is None:
        bodies = agent_bodies(means, cfg, dt, native)
    guarded = guarded_modes(probs, mask, cfg.prob_floor)  # (B, N, K)
    offsets = bodies.offsets
    # centres farther apart than this cannot cost anything: the kernel screens them out
    # (the outermost circle's offset in closed form: no tensor reduction for a constant)
    reach = cfg.length * (1.0 - 1.0 / cfg.circles) + 2.0 * cover_radius(cfg) + cfg.clearance
    screen2 = torch.where(guarded[..., None], (reach + bodies.extra) ** 2, -1.0)
    steps = RSS_STEPS if cfg.terminal and means.shape[1] > 0 else ()
    # steps from which a follower's mode is no longer guarded (0-based into t = 1..T)
    first_free = first_free_step(cfg, dt, means.shape[-2])
    consts = (2.0 * cover_radius(cfg), cfg.clearance, cfg.width + cfg.lateral_margin, cfg.length, brake,
              cfg.leader_brake, dt, first_free, FOLLOWER_COS)
    return bodies, guarded.to(means.dtype), screen2, offsets, steps, consts


def footprint_cost(states, bodies, guarded, cfg: SafetyConfig, brake: float, dt: float):
    """The term's value in plain torch (autograd; the reference of the fused kernel):
    states (B, T+1, 4), guarded (B, N, K) float -> (B,)."""
    g = footprint_margins(states[:, 1:], bodies, cfg)
    free = follower_entries(states[:, 1:].detach(), bodies, cfg, dt)
    cost = (barrier(g, cfg.clearance).masked_fill(free, 0.0).sum(-1) * guarded).sum(dim=(1, 2))
    if cfg.terminal and bodies.at.shape[1] > 0:
        h, ahead = rss_margins(states[:, 1:][:, list(RSS_STEPS)], bodies.at, bodies.velocity, cfg, brake, dt)
        cost = cost + (barrier(h, cfg.clearance).mul(ahead).sum(-1) * guarded).sum(dim=(1, 2))
    return cost
