"""Utility term: reference tracking and control effort (DESIGN.md item 2)."""
from __future__ import annotations

from ..tracking import utility_cost
from .base import CostTerm, Evaluation, register_cost_term


@register_cost_term("utility")
class UtilityTerm(CostTerm):
    def value(self, ev: Evaluation):
        s = ev.scene
        return utility_cost(ev.states, s.reference, ev.controls, s.q, s.r, s.cfg.utility.frame)
