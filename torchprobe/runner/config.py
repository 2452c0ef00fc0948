"""The closed loop's own settings (beside the planner's), as one frozen config.

Used by ``torchprobe run`` (:class:`torchprobe.run_command.RunConfig`) and
``torchprobe eval`` (:class:`torchprobe.evaluation.config.EvalConfig`) under the
key ``loop``; ``--set loop.reference.progress_weight=2`` overrides a field.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from ..config import BeliefConfig, CheckedConfig, ConfigError
from .reference import ReferenceConfig


@dataclass(frozen=True)
class LoopConfig(CheckedConfig):
    """How the closed loop turns observations into the planner's inputs.

    predictor: a registered predictor name. ``glk_speed`` (GLK's lane path with
        yield / hold / close-up speed modes) by default: its modes differ in
        what reveals a driver's φ in these scenes, so the belief can learn.
    history_length: H, observed steps given to the predictor.
    mode_probs: the mode probabilities the planner weighs modes by (see
        :class:`torchprobe.runner.closed_loop.ClosedLoop`): auto / belief / predictor.
    belief: the particle belief's prior and filter.
    reference: the ego's reference and its gap candidates.
    prefill_history: at the start of an episode, fill each agent's history by
        running its first observed state backwards at constant velocity (the
        scenes spawn agents at a steady speed; see ``HistoryBuffer.backfill``).
        Without it the first plans see one observed point per agent, the
        predictor's wide fallback, and brake for everyone (measured in A.1: the
        first plan's safety cost is 70x the second's, and the ego drops back
        behind the trailing car before it has seen anyone react).
    settle_time: [s] an episode ends this long after the ego is wholly inside the
        target lane (None: at the scene's time limit). The paper's metrics are
        decided by then (time to merge and the gaps at the merge; speed and jerks
        are averaged up to the end), and a Monte Carlo run does not spend half
        its time driving down an empty lane.
    """

    predictor: str = "glk_speed"
    history_length: int = 10
    mode_probs: Literal["auto", "belief", "predictor"] = "auto"
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    settle_time: Optional[float] = 2.0
    prefill_history: bool = True

    def check(self, path: str) -> None:
        if not self.predictor.strip():
            raise ConfigError(f"{path}.predictor: expected a predictor name, got {self.predictor!r}")
        if self.history_length < 2:
            raise ConfigError(f"{path}.history_length: expected an integer >= 2, got {self.history_length}")
        if self.settle_time is not None and not self.settle_time >= 0:
            raise ConfigError(f"{path}.settle_time: expected a value >= 0 or null, got {self.settle_time}")
