"""Safety term: the risk-scaled soft barrier (DESIGN.md items 4-5).

Computed by the fused kernel :func:`torchprobe.fused.safety_barrier` (analytic
gradient); ``barrier.py`` and ``risk.py`` hold the plain-torch reference."""
from __future__ import annotations

from ..fused import safety_barrier
from ..native import resolve
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("safety")
class SafetyTerm(CostTerm):
    def value(self, ev: Evaluation):
        s = ev.scene
        b, p = s.cfg.barrier, s.prediction
        cost, risk = safety_barrier(ev.ego_pos, ev.risk_pos, p.means, s.prec, s.bures2, p.probs, s.mask,
                                    s.cfg.risk.alpha, b.L, b.beta, native=resolve(self.backend, ev.ego_pos.device))
        ev._risk = risk
        return cost
