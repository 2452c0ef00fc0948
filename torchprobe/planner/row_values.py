"""What the planner reads of every solved row to choose and report a plan."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..objective import ObjectiveValue

Tensor = torch.Tensor


@dataclass
class RowValues:
    """The objective at each row's best iterate (R = scenes x candidates x guesses).

    Fields:
        total: (R,) objective.
        terms: name -> (R,) unweighted cost term values (the objective's terms of
            non-zero weight).
        states: (R, T+1, 4) the rollout of the row's controls.
        risk: (R, N, K, T) mode risk along it.
        info_per_agent: (R, N) Info^i (zeros without the information term).
        violation: (R,) largest chance-constraint violation, or None (only CC-MPC has one).
    """

    total: Tensor
    terms: dict[str, Tensor]
    states: Tensor
    risk: Tensor
    info_per_agent: Tensor
    violation: Optional[Tensor] = None

    @classmethod
    def from_objective(cls, value: ObjectiveValue) -> "RowValues":
        """From a torch evaluation of the objective (the reference path)."""
        ev = value.evaluation
        info = ev.diagnostics.get("info_per_agent")
        if info is None:
            p = ev.scene.prediction
            info = torch.zeros(value.total.shape[0], p.num_agents, dtype=value.total.dtype, device=value.total.device)
        return cls(total=value.total, terms=value.terms, states=ev.states, risk=ev.risk, info_per_agent=info,
                   violation=ev.diagnostics.get("constraint_violation"))
