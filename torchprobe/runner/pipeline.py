"""The planning pipeline that the batched closed loop and the stock-env
controller share: predict → update the belief → plan, for B rows at once.

Per control step, with ``rows`` the :class:`RowState` carried between steps::

    obs --predict--> Prediction (the planner's predictor, and the belief's observer)
        --update(rows, ...)--> rows.belief (Bayes step on what each driver did
                               since the last step), the predictors' states advanced
    (the caller builds the reference candidates: gaps, a route, a stock road)
        --plan(rows, ...)--> PlanStep (finite controls; braking where not)
        --commit(rows, step)--> warm start, last prediction and plan for the next step

Who calls it: :class:`~torchprobe.runner.closed_loop.ClosedLoop` (B episodes of
the paper's scenes) and :class:`~torchprobe.control.ProbingController` (B = 1, a
stock highway-env env). What differs between them stays with them: where the
observation and the references come from, agent slots (the controller's), and
what is recorded.

Shapes: B rows, N agent slots, M particles, D = 3, K modes, T horizon, C
reference candidates, G initial guesses.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, Optional, Sequence

import torch

from ..belief import posterior_mean_cov
from ..config import BeliefConfig, PlannerConfig
from ..observation import SceneObservation
from ..planner import PlanResult, braking_plan, shift_controls
from ..predictors import Predictor, PredictorOutput
from ..types import AgentReference, EgoState, GaussianMixture
from .belief_update import (BeliefStep, DriverEvidence, agent_reference, belief_mode_probs, belief_observer,
                            executed_ego_path, initial_belief, intended_ego_path, update_belief)
from .driver_likelihood import LaneSnapshot, lane_snapshot
from .driver_modes import driver_mode_probs

Tensor = torch.Tensor


def take_rows(obj: Any, idx: Tensor) -> Any:
    """Select rows ``idx`` (dim 0) of every tensor in ``obj`` (a tensor, a dataclass
    of them, or a tuple / list / dict); other values are returned unchanged."""
    if obj is None:
        return None
    if isinstance(obj, torch.Tensor):
        return obj[idx.to(obj.device)]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        kw = {f.name: take_rows(getattr(obj, f.name), idx) for f in dataclasses.fields(obj) if f.init}
        return dataclasses.replace(obj, **kw)
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return type(obj)(*(take_rows(x, idx) for x in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(take_rows(x, idx) for x in obj)
    if isinstance(obj, dict):
        return {k: take_rows(v, idx) for k, v in obj.items()}
    return obj


@dataclass
class RowState:
    """What the pipeline carries from one control step to the next, one row per
    running episode (B rows); ``take(keep)`` keeps the rows of the episodes still
    running.

    Fields:
        index: the rows' indices into the caller's episodes.
        pred_state / obs_state: the predictor's / the belief's observer's state.
        belief: ParticleBelief (B, N, M, D) after the last update.
        routes: (B, P, 2) the egos' routes (the closed loop's intersection scenes), else None.
        prev_pred: the planner's prediction of the last step (its mode likelihoods
            score this step's observation).
        prev_obs_pred: the observer's prediction of the last step (None without one).
        prev_agents: AgentReference of the last step; prev_path (B, T, 2) the last plan.
        warm: (B, T, 2) the last plan's controls shifted one step (the warm start).
        chosen: (B,) the candidate reference committed to (-1: none yet).
        prev_snapshot: the last observation in each agent's lane frame (the belief's
            observation "driver" scores what the drivers did since), else None.
    """

    index: list
    pred_state: Any
    obs_state: Any
    belief: Any
    routes: Optional[Tensor] = None
    prev_pred: Any = None
    prev_obs_pred: Any = None
    prev_agents: Any = None
    prev_path: Optional[Tensor] = None
    warm: Optional[Tensor] = None
    chosen: Optional[Tensor] = None
    prev_snapshot: Optional[LaneSnapshot] = None

    def take(self, keep: list[int]) -> "RowState":
        idx = torch.tensor(keep, dtype=torch.long)
        kw = {f.name: take_rows(getattr(self, f.name), idx) for f in dataclasses.fields(self) if f.name != "index"}
        return RowState(index=[self.index[i] for i in keep], **kw)

    def forget_plan(self) -> None:
        """Start the next step afresh (nothing was planned): no warm start, and no
        belief update against a prediction the ego did not act on."""
        self.warm = self.prev_pred = self.prev_obs_pred = self.prev_agents = self.prev_path = None


@dataclass
class Prediction:
    """One step's predictions: ``out`` the planner's predictor's, ``seen_by`` the
    belief's observer's (``out`` itself without an observer)."""

    out: PredictorOutput
    seen_by: PredictorOutput


@dataclass
class PlanStep:
    """One batched plan and what the next step needs of it.

    Fields:
        result: the planner's :class:`PlanResult` (its tensors as solved).
        controls: (B, T, 2) finite: the plan, or braking where it was not finite.
        states: (B, T+1, 4) finite, the rollout of ``controls``.
        mixture: what the planner weighed (the prediction, with the belief's
            mode probabilities where the pipeline uses them).
        predicted: the predictor's own mixture (the next belief update weighs its p_k).
        agents: the agent reference used.
        fell_back: (B,) bool, the row brakes: the planner fell back, or its plan was not finite.
        non_finite: (B,) bool, the plan was not finite (the pipeline's own fallback).
        chosen: (B,) the chosen reference candidate (the guess index // G).
    """

    result: PlanResult
    controls: Tensor
    states: Tensor
    mixture: GaussianMixture
    predicted: GaussianMixture
    agents: AgentReference
    fell_back: Tensor
    non_finite: Tensor
    chosen: Tensor


ModeProbs = Literal["auto", "belief", "predictor"]


class PlanningPipeline:
    """predict → belief → plan for B rows (see the module docstring).

    Args:
        planner: a :class:`Planner`, or an object with its ``plan`` signature (then
            ``planner_cfg`` says how it is configured, unless it has a ``cfg``).
        predictor: the planner's predictor; horizon and dt must be the planner's.
        belief: the belief's config (with ``observation == "speed_modes"`` the
            update scores a glk_speed predictor of its own, run beside ``predictor``;
            with ``"driver"`` the planner is given the mode probabilities per candidate,
            ``plan(..., candidate_probs=)``, see :mod:`.driver_modes`).
        mode_probs: what the planner weighs the modes by: "belief"
            (:func:`belief_mode_probs`), "predictor" (as predicted), or "auto": belief
            for the planners that keep one (probing, no_probing), predictor for
            cc_mpc (its chance constraints are the paper's, on predicted probabilities).
        dtype, device: of every tensor.
    """

    def __init__(self, planner: Any, predictor: Predictor, belief: BeliefConfig, mode_probs: ModeProbs = "auto", *,
                 planner_cfg: Optional[PlannerConfig] = None, dtype=torch.float32, device="cpu"):
        self.planner = planner
        cfg = getattr(planner, "cfg", None) or planner_cfg
        if not isinstance(cfg, PlannerConfig):
            raise ValueError(f"planner_cfg: expected a PlannerConfig (the planner has no cfg), got {type(cfg).__name__}")
        self.cfg: PlannerConfig = cfg
        self.objective = self.cfg.effective_objective()
        T, dt = self.objective.horizon, self.objective.dt
        if predictor.horizon != T or abs(predictor.dt - dt) > 1e-9:
            raise ValueError(f"predictor: horizon {predictor.horizon} / dt {predictor.dt} do not match "
                             f"the planner's {T} / {dt}")
        self.predictor = predictor
        self.belief_cfg = belief
        self.observer: Optional[Predictor] = belief_observer(belief, T, dt)
        self.belief_probs = mode_probs == "belief" or (mode_probs == "auto" and self.cfg.name != "cc_mpc")
        # [m/s²] the braking fallback, never beyond the control bounds
        self.fallback_decel = min(abs(self.cfg.fallback_decel), -self.cfg.accel_bounds[0])
        self.dtype, self.device = dtype, torch.device(device)

    # ------------------------------------------------------------------ state

    def initial_state(self, num_agents: int, generators: Sequence[torch.Generator],
                      routes: Optional[Tensor] = None) -> RowState:
        """The state of B = len(generators) rows with ``num_agents`` slots: the
        predictors' initial states and the prior belief (drawn with each row's generator)."""
        B, N = len(generators), num_agents
        return RowState(  # init_state's arguments positional: a user's predictor may name them otherwise
            index=list(range(B)), routes=routes, pred_state=self.predictor.init_state(B, N, self.device, self.dtype),
            obs_state=None if self.observer is None else self.observer.init_state(B, N, self.device, self.dtype),
            belief=initial_belief(self.belief_cfg, N, generators, self.dtype, self.device))

    # ------------------------------------------------------------------ stages

    def predict(self, rows: RowState, obs: SceneObservation) -> Prediction:
        """Run the predictor (and the observer) on ``obs`` from the rows' states."""
        out = self.predictor(obs, rows.pred_state)
        seen_by = out if self.observer is None else self.observer(obs, rows.obs_state)
        return Prediction(out, seen_by)

    def update(self, rows: RowState, obs: SceneObservation, pred: Prediction, generators: Sequence[torch.Generator],
               *, vehicle_length: float = 5.0, vehicle_width: float = 2.0,
               exclude: Optional[Tensor] = None, keep_inputs: bool = False) -> Optional[BeliefStep]:
        """Bayes-update ``rows.belief`` with where each agent went since the last
        step (under the last step's prediction; nothing on the first step), then
        advance the predictors' states to ``pred``'s.

        ``exclude (B, N)``: slots not to update (a vehicle new to its slot was
        not predicted there). ``vehicle_length`` / ``vehicle_width`` [m]: the
        bodies' size, for the leader gap. Returns what the update did (None on a
        step without one), its parts too with ``keep_inputs``.
        """
        driver = self.belief_cfg.observation == "driver"
        step = None
        if rows.prev_pred is not None and (not driver or rows.prev_snapshot is not None):
            seen = obs.agent_mask & obs.history_mask[:, :, -1]
            if exclude is not None:
                seen = seen & ~exclude
            path = executed_ego_path(rows.prev_path, obs.ego[:, :2])
            before = rows.prev_pred if self.observer is None else rows.prev_obs_pred
            evidence = DriverEvidence(rows.prev_snapshot, obs.current[..., 3]) if driver else None
            rows.belief, step = update_belief(rows.belief, before, rows.prev_agents, path, obs.current[..., :2],
                                              seen, self.belief_cfg, self.objective, generators,
                                              pred.seen_by.mode_log_likelihood,
                                              pred.seen_by.mode_log_likelihood_mask, vehicle_length=vehicle_length,
                                              vehicle_width=vehicle_width, driver_evidence=evidence,
                                              keep_inputs=keep_inputs)
        if driver:
            rows.prev_snapshot = lane_snapshot(obs)
        rows.pred_state = pred.out.state
        if self.observer is not None:
            rows.obs_state, rows.prev_obs_pred = pred.seen_by.state, pred.seen_by.mixture
        return step

    @staticmethod
    def belief_mean(rows: RowState) -> Tensor:
        """(B, N, D) φ̂, the belief's posterior mean per agent slot."""
        mean, _ = posterior_mean_cov(rows.belief, validate=False)
        return mean

    def plan(self, rows: RowState, obs: SceneObservation, mixture: GaussianMixture, reference: Tensor,
             v_bar: Tensor | float, candidate_cost: Optional[Tensor] = None) -> PlanStep:
        """The batched plan from ``obs.ego`` along ``reference`` ((B, T+1, 4) or
        (B, C, T+1, 4) candidates, with their selection costs ``candidate_cost
        (B, C)``), with the agents assumed to want speed ``v_bar`` [m/s] (float or
        (B,)) along their lanes. Controls that are not finite become braking."""
        oc = self.objective
        T, dt = oc.horizon, oc.dt
        agents = agent_reference(obs, v_bar, T, dt)
        weighed = mixture
        extra = {} if candidate_cost is None else {"candidate_cost": candidate_cost}
        per_candidate = None
        if self.belief_probs and self.belief_cfg.observation == "driver":
            # the drivers' own model, for each candidate's path (driver_modes.py)
            ref = reference if reference.dim() == 4 else reference[:, None]
            per_candidate = driver_mode_probs(obs, rows.belief, mixture, ref[:, :, 1:, :2], dt, agents.speed,
                                              self.belief_cfg)
            extra["candidate_probs"] = per_candidate
        elif self.belief_probs:
            weighed = dataclasses.replace(mixture, probs=belief_mode_probs(
                rows.belief, mixture, agents, intended_ego_path(obs.ego, rows.prev_path, T, dt), oc))
        result: PlanResult = self.planner.plan(EgoState(obs.ego), reference, weighed, rows.belief, agents,
                                               warm_start=rows.warm, **extra)
        d = result.diagnostics
        controls, states = result.controls.detach(), result.states.detach()
        bad = ~(torch.isfinite(controls).flatten(1).all(1) & torch.isfinite(states).flatten(1).all(1))
        if bool(bad.any()):  # never send NaN, even if the planner did not flag it
            fb_u, fb_x = braking_plan(obs.ego, T, dt, self.fallback_decel)
            controls = torch.where(bad[:, None, None], fb_u, controls)
            states = torch.where(bad[:, None, None], fb_x, states)
        fell_back = d.fell_back.detach().to(torch.bool).reshape(-1) | bad.to(d.fell_back.device)
        chosen = d.chosen.detach() // max(len(self.cfg.guesses), 1)
        if per_candidate is not None:  # what the returned plan weighed the modes by
            pick = chosen.to(per_candidate.device)
            weighed = dataclasses.replace(mixture, probs=per_candidate[torch.arange(len(pick)), pick])
        return PlanStep(result=result, controls=controls, states=states, mixture=weighed, predicted=mixture,
                        agents=agents, fell_back=fell_back, non_finite=bad, chosen=chosen)

    @staticmethod
    def commit(rows: RowState, step: PlanStep, chosen: Optional[Tensor] = None) -> None:
        """Carry ``step`` to the next control step: the warm start, the candidate
        committed to (``chosen``, default the plan's), and the prediction, agent
        reference and plan that the next belief update scores."""
        rows.warm = shift_controls(step.controls)
        rows.chosen = step.chosen if chosen is None else chosen
        rows.prev_pred, rows.prev_agents, rows.prev_path = step.predicted, step.agents, step.states[:, 1:, :2]
