"""Footprint term of the safety layer: the ego's body kept out of every guarded
mode's body along the horizon, and the RSS terminal condition at its end
(:mod:`torchprobe.safety.layer`). Not probability-weighted: a mode above the
floor is a constraint, not a risk to trade.

The agents' bodies are plan-independent: the solver computes them once per solve
and leaves them in ``ev.aux["safety_bodies"]`` (computed here if absent).
"""
from __future__ import annotations

from ..config import SafetyConfig
from ..safety.layer import RSS_STEPS, agent_bodies, barrier, footprint_margins, guarded_modes, rss_margins
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("footprint")
class FootprintTerm(CostTerm):
    def __init__(self, weight: float, cfg: SafetyConfig | None = None, brake: float = 5.0):
        super().__init__(weight)
        self.cfg = cfg or SafetyConfig()
        self.brake = float(brake)  # [m/s²] the ego's braking bound, b_min of the terminal condition

    def value(self, ev: Evaluation):
        s, c = ev.scene, self.cfg
        p = s.prediction
        bodies = ev.aux.get("safety_bodies")
        if bodies is None:
            bodies = agent_bodies(p.means, c, s.cfg.dt)
        guarded = guarded_modes(p.probs, s.mask, c.prob_floor).to(ev.states.dtype)  # (B, N, K)
        g = footprint_margins(ev.states[:, 1:], bodies, c)
        cost = (barrier(g, c.clearance).sum(-1) * guarded).sum(dim=(1, 2))
        if c.terminal and p.means.shape[1] > 0:
            g_t, ahead = rss_margins(ev.states[:, 1:][:, list(RSS_STEPS)], bodies.at, bodies.velocity, c,
                                     self.brake, s.cfg.dt)
            cost = cost + (barrier(g_t, c.clearance).mul(ahead).sum(-1) * guarded).sum(dim=(1, 2))
        return cost
