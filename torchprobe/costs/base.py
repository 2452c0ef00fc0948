"""Cost-term interface, the per-evaluation cache, and the registry."""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import torch

from ..dynamics import applied_controls, rollout
from ..registry import registrar
from ..risk import mode_risk
from ..scene import PreparedScene

Tensor = torch.Tensor


class Evaluation:
    """One evaluation of a control batch: the rollout and the quantities several
    terms share (risk), computed at most once.

    Attributes:
        controls: (B, T, 2) the controls applied (the commanded yaw rate times the
            yaw authority, :mod:`torchprobe.dynamics`); states: (B, T+1, 4); ego_pos: (B, T, 2).
        aux: solver state a term may read (e.g. ``multipliers`` of the chance term).
        diagnostics: dict of per-term extras (e.g. ``info_per_agent`` (B, N)).
    """

    def __init__(self, scene: PreparedScene, controls: Tensor, aux: dict | None = None):
        self.scene = scene
        self.aux = aux or {}
        self.states = rollout(scene.state0, controls, scene.cfg.dt, turn_speed=scene.cfg.turn_speed)
        self.controls = applied_controls(controls, self.states, scene.cfg.turn_speed)
        self.ego_pos = self.states[:, 1:, :2]
        self.diagnostics: dict[str, Tensor] = {}
        self._risk: Tensor | None = None

    @property
    def risk_pos(self) -> Tensor | None:
        """Where the ego's Gaussian is centred for the risk: None for the plan itself
        (``cfg.risk.about == "plan"``), else the reference positions (B, T, 2)."""
        return None if self.scene.cfg.risk.about == "plan" else self.scene.reference[:, 1:, :2]

    @property
    def risk(self) -> Tensor:
        """(B, N, K, T) mode risk, without gradient (the safety term, which needs its
        gradient, computes it itself and leaves it here)."""
        if self._risk is None:
            s = self.scene
            pos = self.ego_pos if self.risk_pos is None else self.risk_pos
            p = s.prediction
            with torch.no_grad():
                self._risk = mode_risk(pos, p.means, p.probs, s.bures2, s.cfg.risk.alpha)
        return self._risk


class CostTerm(ABC):
    """A named cost term; the objective sums ``weight * value`` over terms.

    ``value`` returns the unweighted cost per scene (B,), lower is better.
    """

    name: str = "term"
    #: auto | native | torch: which kernel a term with a native one runs (torchprobe.native.resolve;
    #: the planner sets it from ``planner.backend``)
    backend: str = "auto"

    def __init__(self, weight: float):
        self.weight = float(weight)

    @abstractmethod
    def value(self, ev: Evaluation) -> Tensor:
        ...

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, weight={self.weight})"


COST_TERMS: dict[str, type[CostTerm]] = {}


_register_cost_term = registrar(COST_TERMS, "cost term")


def register_cost_term(name: str) -> Callable[[type[CostTerm]], type[CostTerm]]:
    """Class decorator: make a cost term available by ``name``."""
    return _register_cost_term(name)
