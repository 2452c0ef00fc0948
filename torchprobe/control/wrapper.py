"""The controller as a gymnasium wrapper: ``env.step(None)`` drives the env with
the probing planner, and ``info["torchprobe"]`` says what it did.

Why a wrapper: the rest of a gymnasium pipeline (``RecordEpisodeStatistics``,
``RecordVideo``, a user's logging wrapper) then runs unchanged around a
planner-driven env; they pass the action on, so ``None`` stands for the
planner's (``step()`` alone works on the wrapper itself). Given an action,
``step(action)`` applies it instead and the planner runs in shadow mode: it
still tracks the agents and updates its belief, and reports what it would have
done (to compare a human or RL policy with it).
In shadow mode the belief scores the drivers against the ego's *planned* path
from where the ego actually is, not the path the given actions drive.
"""
from __future__ import annotations

from typing import Any, Optional

import gymnasium
import numpy as np

from ..config import PlannerConfig
from .controller import ProbingController


class ProbingWrapper(gymnasium.Wrapper):
    """A highway-env env driven by a :class:`ProbingController`.

    Example:
        env = ProbingWrapper(make_stock_env("highway-v0"), PlannerConfig(name="probing"))
        obs, info = env.reset(seed=0)
        obs, reward, terminated, truncated, info = env.step(None)    # the planner's action
        report = info.get("torchprobe")    # its controls (a, ω), phi φ̂ (N, D), ...

    Args:
        env: a highway-env env with continuous actions (``make_stock_env``).
        planner_cfg, predictor, **options: the controller's (:class:`ProbingController`),
            or ``controller=`` one already built.

    ``info["torchprobe"]`` (a dict): ``planned`` (the controller's action), ``applied`` (what
    was sent), ``shadow`` (an action was given), ``controls`` (2,) [a, ω],
    ``phi`` (N, D), ``agent_mask`` (N,), ``fell_back``, ``fallback_reason``,
    ``safety_intervened``, ``progress`` [m] and ``timing`` [ms per stage].
    """

    def __init__(self, env: gymnasium.Env, planner_cfg: Optional[PlannerConfig] = None,
                 predictor: Any = None, *, controller: Optional[ProbingController] = None, **options):
        super().__init__(env)
        if controller is not None and (planner_cfg is not None or predictor is not None or options):
            raise ValueError("controller: give a ProbingController or its arguments, not both")
        self.controller = controller or ProbingController(planner_cfg, predictor, **options)

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset(self.env, seed=seed)
        return obs, info

    def step(self, action: Any = None):
        planned = self.controller.act(self.env)
        applied = planned if action is None else action
        obs, reward, terminated, truncated, info = self.env.step(applied)
        info = dict(info)
        info["torchprobe"] = self._report(planned, applied, shadow=action is not None)
        return obs, reward, terminated, truncated, info

    def _report(self, planned: np.ndarray, applied: Any, shadow: bool) -> dict:
        last = self.controller.last
        return dict(planned=planned, applied=np.asarray(applied), shadow=shadow, controls=last.controls,
                    phi=last.phi, agent_mask=last.agent_mask, fell_back=last.fell_back,
                    fallback_reason=last.fallback_reason, safety_intervened=last.safety_intervened,
                    progress=last.progress, timing=dict(last.timing))
