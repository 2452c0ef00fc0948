"""Chance-constraint term for the CC-MPC baseline, by augmented Lagrangian.

    value = Σ (1/(2ρ)) (max(0, λ - ρ g)² - λ²)

with multipliers λ (B, N, K, T) kept by the solver in ``ev.aux["multipliers"]``
(zeros if absent) and updated between iterations as λ <- max(0, λ - ρ g); the
agents' footprint circles and covariance entries, plan-independent, in
``ev.aux["chance_agents"]`` / ``ev.aux["chance_cov"]`` (computed here if absent).
"""
from __future__ import annotations

import torch

from ..chance import chance_margins, violation
from ..config import ChanceConfig
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("chance")
class ChanceTerm(CostTerm):
    def __init__(self, weight: float, cfg: ChanceConfig | None = None):
        super().__init__(weight)
        self.cfg = cfg or ChanceConfig()

    def value(self, ev: Evaluation):
        s = ev.scene
        p = s.prediction
        c = self.cfg
        g = chance_margins(ev.ego_pos, p.means, p.covs, p.probs, s.mask, c.epsilon, c.r_safe,
                           ego_heading=ev.states[:, 1:, 2], circles=c.circles, length=c.length,
                           width=c.width, agents=ev.aux.get("chance_agents"), cov=ev.aux.get("chance_cov"))
        lam = ev.aux.get("multipliers")
        if lam is None:
            lam = torch.zeros_like(g)
        rho = self.cfg.penalty
        ev.diagnostics["chance_margins"] = g
        ev.diagnostics["constraint_violation"] = violation(g.detach())
        return ((torch.relu(lam - rho * g) ** 2 - lam**2) / (2 * rho)).sum(dim=(1, 2, 3))
