"""Closed-loop evaluation: B highway-env episodes stepped together, one batched
planner call per control step (10 Hz).

Each control step, for the episodes still running (rows of the batch)::

    env --observe--> SceneObservation --predictor (stateful)--> GaussianMixture
        --belief update (previous prediction vs. where the agents went; by
          default the prediction of the belief's own speed-modes observer)-->
        ParticleBelief --reference (+ gap candidates)--> Planner.plan (one call)
        --u(0) = (a, ω) -> action_from_controls--> env.step

Predict, belief and plan are :class:`~torchprobe.runner.pipeline.PlanningPipeline`'s,
the code :class:`~torchprobe.control.ProbingController` runs on stock envs; this
module adds the scenes' envs, their references and the per-episode records.

An episode that ends (crash, time out, or ``max_steps``) gets one last
observation and belief update, then its row leaves the batch; the others go on.
Every per-episode quantity that lives in the batch (predictor state, belief,
warm start, last prediction and plan) is indexed by row, so an episode's result
does not depend on which others share its batch (up to floating-point
reduction order; tests/runner/test_closed_loop.py checks equality).

Determinism: the envs are reset with their seed and the belief draws from one
``torch.Generator`` per episode seeded with it; nothing uses a global RNG.

A predictor's state (``Predictor.init_state``) must hold B-major tensors (or
dataclasses / tuples of them), as GLK's does: rows are dropped by indexing
dimension 0.

Shapes: B episodes, N agent slots (the largest agent count of the batch; fewer
agents are padded and masked), T horizon, C reference candidates.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np
import torch

from ..config import PlannerConfig
from ..envs import make_env
from ..envs.observe import HistoryBuffer, observe, stack_observations
from ..observation import AgentLanes, SceneObservation
from ..planner import Planner
from ..predictors import Predictor, make_predictor
from .config import LoopConfig
from .estimation import ESTIMATOR_KEYS, defensive_probability, estimator_metrics
from .metrics import EpisodeResult, episode_metrics
from .pipeline import PlanningPipeline, PlanStep, RowState, take_rows
from .reference import build_reference, candidate_costs, unused_candidate_costs
from .route import route_reference

__all__ = ["ClosedLoop", "RowState", "run_episodes", "take_rows", "to_observation"]

Tensor = torch.Tensor


def to_observation(arrays: dict, dtype=torch.float32, device="cpu") -> SceneObservation:
    """A :class:`SceneObservation` from :func:`~torchprobe.envs.observe.observe` /
    ``stack_observations`` arrays."""
    f = dict(dtype=dtype, device=device)
    lanes = arrays["lanes"]
    return SceneObservation(
        history=torch.as_tensor(arrays["history"], **f),
        history_mask=torch.as_tensor(arrays["history_mask"], dtype=torch.bool, device=device),
        agent_mask=torch.as_tensor(arrays["agent_mask"], dtype=torch.bool, device=device),
        ego=torch.as_tensor(arrays["ego"], **f),
        lanes=AgentLanes(centerlines=torch.as_tensor(lanes["centerlines"], **f),
                         widths=torch.as_tensor(lanes["widths"], **f),
                         mask=torch.as_tensor(lanes["mask"], dtype=torch.bool, device=device)),
        dt=float(arrays["dt"]))


@dataclass
class _Episode:
    """Per-episode bookkeeping (numpy / Python, outside the batch)."""

    scene: str
    seed: int
    env: Any
    history: HistoryBuffer
    generator: torch.Generator
    v_bar: float
    lane_y: float
    origin_y: float
    lane_width: float
    vehicle_length: float
    num_agents: int
    ego: list
    agents: list
    in_lane: list
    crashed: list
    controls: list
    fell_back: list
    safety_intervened: list
    candidate: list
    info: list
    violation: list
    phi: list
    extra: dict
    agent_phi: np.ndarray
    agent_defensive: np.ndarray
    threshold: Optional[float] = None  # φ₂ between the drivers' types (None: no types)
    p_def: list = field(default_factory=list)  # P(defensive) (N,) per step
    updates: list = field(default_factory=list)  # with log_updates: one dict per agent updated per step
    defensive: list = field(default_factory=list)  # the true types (N,) per step
    steps: int = 0
    done: bool = False
    terminated: bool = False
    truncated: bool = False
    fallbacks: int = 0
    safety_interventions: int = 0
    merged_at: Optional[int] = None
    route: Optional[np.ndarray] = None  # (P, 2) the ego's route (intersection scenes), else None
    stop: float = math.nan  # [m] along the route: the ego's centre at its stop line (NaN: none)


#: Per-step arrays kept with ``record=True`` (see :class:`EpisodeResult`'s trajectory).
_RECORDED = ("risk", "probs", "pred_means", "pred_covs", "plan", "particles", "log_weights", "frames")


class ClosedLoop:
    """B episodes in lock-step with one batched planner call per control step.

    Example:
        loop = ClosedLoop(["A.1", "A.2"], PlannerConfig(name="probing"))
        results = loop.run(seeds=[0, 0], max_steps=150)   # list[EpisodeResult]

    Args:
        scenes: a scene name, or one per episode (mixed agent counts are padded to
            the largest).
        planner_cfg: the planner's config (ignored when ``planner`` is given).
        loop: the loop's settings (:class:`LoopConfig`: predictor, history, belief,
            reference, mode probabilities, settle time, history prefill); the one
            set of defaults that ``torchprobe run``, ``torchprobe eval`` and
            :func:`run_episodes` share. With ``loop.belief.observation ==
            "speed_modes"`` the belief update runs on a glk_speed predictor of its
            own, called beside the planner's predictor every step.
        predictor: a :class:`Predictor` instance to use instead of ``loop.predictor``
            (e.g. one built in Python around a user's model).
        planner: an object with the :meth:`Planner.plan` signature (tests inject
            one); default ``Planner(planner_cfg)``.
        env_overrides: scene config fields for every env (``make_env``).
        record: keep the trajectories in each result.
        render: with ``record``, keep an ``rgb_array`` frame per step (for videos).
        log_updates: keep each belief update's parts with the drivers' true φ
            (:meth:`update_log`; what ``torchprobe behaviour record`` saves).
        dtype, device: of every tensor in the loop (the envs are numpy float64).

    ``loop.mode_probs`` picks the mode probabilities the planner weighs the modes
    by: "belief" (:func:`belief_mode_probs`: the predictor's probabilities
    reweighted by how the believed φ react to the ego's intended motion),
    "predictor" (as predicted), or "auto": belief for the planners that keep a
    belief (probing, no_probing), predictor for cc_mpc (its chance constraints
    are the paper's, on the predicted probabilities).
    """

    def __init__(self, scenes: str | Sequence[str], planner_cfg: Optional[PlannerConfig] = None,
                 loop: Optional[LoopConfig] = None, *, predictor: Optional[Predictor] = None, planner: Any = None,
                 env_overrides: Optional[dict] = None, record: bool = True, render: bool = False,
                 log_updates: bool = False, dtype=torch.float32, device="cpu"):
        if loop is not None and not isinstance(loop, LoopConfig):
            raise ValueError(f"loop: expected a LoopConfig, got {type(loop).__name__}")
        self.loop = loop = loop or LoopConfig()
        self.scenes = [scenes] if isinstance(scenes, str) else list(scenes)
        self.planner = planner if planner is not None else Planner(planner_cfg or PlannerConfig())
        self.cfg: PlannerConfig = getattr(self.planner, "cfg", planner_cfg or PlannerConfig())
        self.objective = self.cfg.effective_objective()
        T, dt = self.objective.horizon, self.objective.dt
        self.predictor = predictor if predictor is not None else make_predictor(loop.predictor, horizon=T, dt=dt)
        self.predictor_name = loop.predictor if predictor is None else getattr(self.predictor, "name", "custom")
        self.pipeline = PlanningPipeline(self.planner, self.predictor, loop.belief, loop.mode_probs,
                                         planner_cfg=self.cfg, dtype=dtype, device=device)
        self.observer: Optional[Predictor] = self.pipeline.observer
        self.belief_cfg = loop.belief
        self.reference_cfg = loop.reference
        self.env_overrides = dict(env_overrides or {})
        self.history_length = loop.history_length
        self.dtype, self.device = dtype, device
        self.record = record
        self.render = bool(render and record)
        self.log_updates = log_updates
        self.settle_time = loop.settle_time
        self.prefill_history = loop.prefill_history
        self.batch_id = ""
        self.episodes: list[_Episode] = []
        self.max_steps: Optional[int] = None

    # ------------------------------------------------------------------ episode set-up

    def reset(self, seeds: Sequence[int], max_steps: Optional[int] = None) -> None:
        """Make and reset one env per seed (``scenes`` has one entry, or one per seed)."""
        seeds = [int(s) for s in seeds]
        scenes = self.scenes * len(seeds) if len(self.scenes) == 1 else self.scenes
        if len(scenes) != len(seeds):
            raise ValueError(f"seeds: expected {len(scenes)} (one per scene), got {len(seeds)}")
        self.max_steps = max_steps
        if self.render:
            from ..report.video import ensure_runtime_dir

            ensure_runtime_dir()  # SDL's XDG_RUNTIME_DIR warning otherwise
        envs = [make_env(sc, render_mode="rgb_array" if self.render else None, **self.env_overrides)
                for sc in scenes]
        counts = [e.unwrapped.scene.num_agents for e in envs]
        N = max(counts, default=0)
        self.episodes = []
        for sc, seed, env, n in zip(scenes, seeds, envs, counts):
            _, info = env.reset(seed=seed)
            u = env.unwrapped
            if abs(1.0 / u.scene.policy_frequency - self.objective.dt) > 1e-9:
                raise ValueError(f"scene {sc}: control step {1.0 / u.scene.policy_frequency} s differs from the "
                                 f"planner's dt {self.objective.dt} s")
            route = u.route_polyline()
            if route is not None:  # intersection: no target lane; the route instead
                v_bar, lane_y, origin_y, width = float(u.route_speed), math.nan, math.nan, math.nan
            else:
                lane = u.road.network.get_lane(u.target_lane_index)
                x0 = float(info["ego"][0])
                v_bar, width = float(u.scene.v_bar), float(lane.width_at(0.0))
                lane_y = float(lane.position(x0, 0.0)[1])
                origin_y = float(u.road.network.get_lane(u.vehicle.lane_index).position(x0, 0.0)[1])
            ep = _Episode(
                scene=sc, seed=seed, env=env, history=HistoryBuffer(N, self.history_length),
                generator=torch.Generator(device=self.device).manual_seed(seed), v_bar=v_bar,
                lane_y=lane_y, origin_y=origin_y, lane_width=width,
                vehicle_length=float(u.vehicle.LENGTH), num_agents=n,
                ego=[], agents=[], in_lane=[], crashed=[], controls=[], fell_back=[], safety_intervened=[],
                candidate=[], info=[], violation=[], phi=[], extra={k: [] for k in _RECORDED},
                agent_phi=np.array(info["agent_phi"]), agent_defensive=np.array(info["agent_defensive"]),
                route=route, stop=_stop_arc(u, route),
                threshold=u.type_threshold())
            self._record_info(ep, info, N, u.goal_reached(info))
            if self.prefill_history:
                ep.history.record_env(u)
                ep.history.backfill(self.objective.dt)
            if self.render:
                ep.extra["frames"].append(np.asarray(env.render(), dtype=np.uint8))
            self.episodes.append(ep)
        kinds = {ep.route is not None for ep in self.episodes}
        if len(kinds) > 1:
            raise ValueError(f"scenes: lane-change and intersection scenes cannot share a batch, got {scenes}")
        routes = None
        if kinds == {True}:  # pad the routes to one length by repeating their last point
            P = max(len(ep.route) for ep in self.episodes)
            routes = torch.tensor(np.stack([np.concatenate([ep.route, np.repeat(ep.route[-1:], P - len(ep.route), 0)])
                                            for ep in self.episodes]), dtype=self.dtype, device=self.device)
        self._t = 0
        self._planner_ms: list[float] = []
        self._timing = dict(sim_s=0.0, observe_s=0.0, predict_s=0.0, belief_s=0.0, plan_s=0.0)
        self.batch_id = f"{os.getpid()}-{time.time_ns()}-{id(self):x}"
        self._t0 = time.perf_counter()
        self._wall = 0.0
        self._num_agents = N
        self.rows = self.pipeline.initial_state(N, [e.generator for e in self.episodes], routes)

    @staticmethod
    def _record_info(ep: _Episode, info: dict, N: int, goal: bool) -> None:
        ag = np.zeros((N, 4))
        a = np.asarray(info["agents"], float).reshape(-1, 4)
        ag[: a.shape[0]] = a
        ep.ego.append(np.asarray(info["ego"], float))
        ep.agents.append(ag)
        ep.in_lane.append(goal)  # in the target lane (lane change) or across (intersection)
        ep.crashed.append(bool(info["crashed"]))
        ep.agent_phi = np.array(info["agent_phi"])
        dfn = np.zeros(N, dtype=bool)
        d = np.asarray(info["agent_defensive"], dtype=bool).reshape(-1)
        dfn[: d.shape[0]] = d
        ep.defensive.append(dfn)

    # ------------------------------------------------------------------ one control step

    @property
    def active(self) -> list[int]:
        """Indices (into ``episodes``) of the episodes still in the batch."""
        return list(self.rows.index)

    def step(self) -> bool:
        """One control step for every running episode; False once all have ended.

        Stages: observe and predict, update the belief, drop the episodes that
        ended, build the references and plan, apply the first control.
        """
        if not self.rows.index:
            return False
        eps = [self.episodes[e] for e in self.rows.index]
        obs, pred = self._observe_and_predict(eps)
        self._update_belief(eps, obs, pred)
        keep = [i for i, ep in enumerate(eps) if not ep.done]
        mixture = pred.out.mixture
        if len(keep) < len(eps):
            idx = torch.tensor(keep, dtype=torch.long)
            self.rows = self.rows.take(keep)
            obs, mixture = take_rows(obs, idx), take_rows(mixture, idx)
            eps = [eps[i] for i in keep]
        if not eps:
            self._wall = time.perf_counter() - self._t0
            return False
        tick = time.perf_counter()
        plan, probing = self._plan(eps, obs, mixture)
        self._planner_ms.append(1000.0 * (time.perf_counter() - tick))
        self._lap("plan_s", tick)
        self._apply(eps, plan, probing)
        self._t += 1
        return True

    def _observe_and_predict(self, eps: list):
        """Observe every running env, then predict (every row, ended ones too: a
        predictor's output may carry the likelihood of this observation under its
        previous modes, for the belief). Returns obs and the pipeline's Prediction."""
        tick = time.perf_counter()
        obs = to_observation(stack_observations([observe(ep.env.unwrapped, ep.history) for ep in eps]),
                             self.dtype, self.device)
        tick = self._lap("observe_s", tick)
        pred = self.pipeline.predict(self.rows, obs)
        self._lap("predict_s", tick)
        return obs, pred

    def _update_belief(self, eps: list, obs, pred) -> None:
        """Bayes-update the belief with what each driver did since the last step
        (under the last step's prediction), and record φ̂."""
        tick = time.perf_counter()
        rows = self.rows
        step = self.pipeline.update(rows, obs, pred, [ep.generator for ep in eps], vehicle_length=eps[0].vehicle_length,
                                    keep_inputs=self.log_updates)
        if step is not None and step.inputs is not None:
            self._log_updates(eps, step)
        mean = self.pipeline.belief_mean(rows)
        p_def = None
        if any(ep.threshold is not None for ep in eps):  # scenes whose drivers have types
            thr = [math.nan if ep.threshold is None else ep.threshold for ep in eps]
            p_def = defensive_probability(rows.belief, torch.tensor(thr, dtype=self.dtype, device=self.device))
            p_def = p_def.detach().cpu().double().numpy()
        for i, ep in enumerate(eps):
            ep.phi.append(mean[i].detach().cpu().double().numpy())
            if p_def is not None:
                ep.p_def.append(p_def[i])
            if self.record:
                ep.extra["particles"].append(rows.belief.particles[i].detach().cpu().numpy())
                ep.extra["log_weights"].append(rows.belief.log_weights[i].detach().cpu().numpy())
        self._lap("belief_s", tick)

    @staticmethod
    def _log_updates(eps: list, step) -> None:
        """Keep the parts of this step's update of every agent it updated, with its true φ."""
        parts = {k: getattr(step.inputs, k).detach().cpu().numpy()
                 for k in ("distances", "speed", "lane", "log_probs", "log_obs")}
        updated = step.updated.detach().cpu().numpy()
        for i, ep in enumerate(eps):
            for j in np.flatnonzero(updated[i, : ep.num_agents]):
                ep.updates.append(dict({k: v[i, j] for k, v in parts.items()}, step=ep.steps, agent=int(j),
                                       phi=np.asarray(ep.agent_phi[j], dtype=np.float64),
                                       defensive=bool(ep.defensive[-1][j])))

    def update_log(self) -> list[list[dict]]:
        """Per episode (in the order of the seeds), the updates kept with ``log_updates``:
        one dict per (step, agent) with the :class:`~.update_inputs.UpdateInputs` fields
        (distances (K, T), the others (K,)), step, agent, phi (3,) and defensive."""
        return [list(ep.updates) for ep in self.episodes]

    def _plan(self, eps: list, obs, mixture) -> tuple[PlanStep, torch.Tensor]:
        """The references (gap candidates or route speeds) and the candidates'
        selection costs, then the pipeline's batched plan.
        Returns (the PlanStep, probing (B,) bool)."""
        rows, oc = self.rows, self.objective
        T, dt = oc.horizon, oc.dt
        kw = dict(dtype=self.dtype, device=self.device)
        v_bar = torch.tensor([ep.v_bar for ep in eps], **kw)
        lane_y = torch.tensor([ep.lane_y for ep in eps], **kw)
        origin_y = torch.tensor([ep.origin_y for ep in eps], **kw)
        speed = v_bar if self.reference_cfg.desired_speed is None else torch.full_like(
            v_bar, self.reference_cfg.desired_speed)
        current = torch.where(obs.agent_mask[..., None], obs.current, torch.zeros_like(obs.current))
        rc = self.reference_cfg
        # before commit_time the ego probes: every gap candidate noses in where the ego
        # is (runner/reference.py), switching is free
        probing = torch.tensor([ep.steps * dt < rc.commit_time for ep in eps], device=self.device)
        valid = None  # (B, C) which gap candidates are real (lane-change scenes)
        if rows.routes is not None:
            stop = torch.tensor([ep.stop for ep in eps], **kw)
            reference = route_reference(obs.ego, rows.routes, T, dt, speed, rc.route_speeds, rc.route_accel,
                                        stop=stop, brake=-self.pipeline.cfg.accel_bounds[0], box_fraction=rc.box_fraction)
        else:
            reference, valid = build_reference(obs.ego, current, obs.agent_mask, T, dt, lane_y, speed, rc,
                                               origin_y if rc.hold == "origin" else None, probing=probing)
        cand_cost = None
        if reference.dim() == 4 and (rc.progress_weight > 0 or rc.switch_cost > 0):
            cand_cost = candidate_costs(reference, speed * (T * dt), rows.chosen, rc, switching=~probing)
        if valid is not None:
            shut = unused_candidate_costs(valid).to(**kw)
            cand_cost = shut if cand_cost is None else cand_cost + shut
        return self.pipeline.plan(rows, obs, mixture, reference, v_bar, cand_cost), probing

    def _apply(self, eps: list, plan: PlanStep, probing: torch.Tensor) -> None:
        """Send each episode the first control of its (finite) plan, step the envs,
        record the step, and carry the warm start, the commitment and this step's
        prediction to the next step."""
        tick = time.perf_counter()
        result, mixture, states = plan.result, plan.mixture, plan.states
        dt = self.objective.dt
        fell_back = plan.fell_back.cpu().numpy().astype(bool).copy()
        si = result.diagnostics.safety_intervened  # None: a planner without the safety layer
        intervened = (np.zeros(len(eps), dtype=bool) if si is None
                      else si.detach().cpu().numpy().astype(bool).reshape(len(eps)))
        chosen = plan.chosen.cpu().numpy()
        info = result.diagnostics.info_per_agent.detach().cpu().double().numpy()
        violation = result.diagnostics.constraint_violation.detach().cpu().double().numpy()
        u0 = plan.controls[:, 0].detach().cpu().double().numpy()
        if self.record:
            rec = dict(risk=result.diagnostics.risk.detach().amax(-1), probs=mixture.probs.detach(),
                       pred_means=mixture.means.detach(), pred_covs=mixture.covs.detach(), plan=states)
            rec = {k: v.cpu().numpy() for k, v in rec.items()}
            for i, ep in enumerate(eps):
                for k, v in rec.items():
                    ep.extra[k].append(v[i])
        tick = self._lap("belief_s", tick)  # bookkeeping of the step, counted with the belief

        for i, ep in enumerate(eps):
            u = ep.env.unwrapped
            a, w = float(u0[i, 0]), float(u0[i, 1])
            action = u.action_from_controls(a, w)
            if not np.all(np.isfinite(action)):
                action = u.action_from_controls(-self.pipeline.fallback_decel, 0.0)
                fell_back[i] = True
            _, _, term, trunc, inf = ep.env.step(action)
            ep.steps += 1
            ep.fallbacks += int(fell_back[i])
            ep.safety_interventions += int(intervened[i])
            self._record_info(ep, inf, self._num_agents, u.goal_reached(inf))
            ep.controls.append(np.array([a, w]))
            ep.fell_back.append(bool(fell_back[i]))
            ep.safety_intervened.append(bool(intervened[i]))
            ep.candidate.append(int(chosen[i]))
            ep.info.append(info[i])
            ep.violation.append(float(violation[i]))
            limit = self.max_steps is not None and ep.steps >= self.max_steps
            if self.settle_time is not None and ep.merged_at is None and ep.in_lane[-1]:
                ep.merged_at = ep.steps
            if ep.merged_at is not None and (ep.steps - ep.merged_at) * dt >= self.settle_time - 1e-9:
                limit = True
            ep.terminated, ep.truncated = bool(term), bool(trunc or (limit and not term))
            ep.done = ep.terminated or ep.truncated
            if self.render:
                ep.extra["frames"].append(np.asarray(ep.env.render(), dtype=np.uint8))
        self._lap("sim_s", tick)

        # a choice among the coinciding probing candidates commits to nothing: -1
        # (none), so the first committed step is free to pick any gap
        chosen_t = plan.chosen
        self.pipeline.commit(self.rows, plan, torch.where(probing.to(chosen_t.device),
                                                          torch.full_like(chosen_t, -1), chosen_t))

    def _lap(self, key: str, since: float) -> float:
        now = time.perf_counter()
        self._timing[key] += now - since
        return now

    # ------------------------------------------------------------------ results

    def results(self) -> list[EpisodeResult]:
        """One :class:`EpisodeResult` per episode (in the order of the seeds)."""
        ms = float(np.mean(self._planner_ms)) if self._planner_ms else math.nan
        wall = self._wall or (time.perf_counter() - self._t0)
        out = []
        for ep in self.episodes:
            ego, agents = np.stack(ep.ego), np.stack(ep.agents)
            mask = np.zeros(self._num_agents, dtype=bool)
            mask[: ep.num_agents] = True
            m = episode_metrics(ego, agents, mask, np.array(ep.in_lane), np.array(ep.crashed), self.objective.dt,
                                ep.lane_y, ep.lane_width, ep.vehicle_length, goal="cross" if ep.route is not None
                                else "merge")
            phi = np.stack(ep.phi)[:, : ep.num_agents] if ep.phi else np.zeros((0, ep.num_agents, 3))
            n = ep.num_agents
            p_def = np.stack(ep.p_def)[:, :n] if ep.p_def else np.zeros((0, n))
            truth = np.stack(ep.defensive)[: len(p_def), :n]
            est = (estimator_metrics(p_def, truth, m["merge_step"], self.objective.dt) if ep.threshold is not None
                   else dict.fromkeys(ESTIMATOR_KEYS, math.nan))
            ranking = [int(i) for i in np.argsort(-phi[-1, :, 1], kind="stable")] if len(phi) else []
            traj = None
            if self.record:
                S = ep.steps
                traj = dict(ego=ego, agents=agents[:, : ep.num_agents],
                            controls=np.stack(ep.controls) if S else np.zeros((0, 2)),
                            in_target_lane=np.array(ep.in_lane), crashed=np.array(ep.crashed, dtype=bool),
                            fell_back=np.array(ep.fell_back, dtype=bool),
                            safety_intervened=np.array(ep.safety_intervened, dtype=bool),
                            info=np.stack(ep.info)[:, : ep.num_agents] if S else np.zeros((0, ep.num_agents)),
                            mode_names=tuple(getattr(self.predictor, "mode_names", ())))
                n = ep.num_agents
                for k, v in ep.extra.items():
                    if v and k != "plan" and k != "frames":
                        traj[k] = np.stack(v)[:, :n]
                    elif v:
                        traj[k] = np.stack(v)
            out.append(EpisodeResult(
                scene=ep.scene, seed=ep.seed, planner=self.cfg.name, predictor=str(self.predictor_name),
                steps=ep.steps, duration=ep.steps * self.objective.dt, terminated=ep.terminated,
                truncated=ep.truncated, success=m["success"], collision=m["collision"],
                time_to_merge=m["time_to_merge"], time_to_cross=m["time_to_cross"], merge_step=m["merge_step"], gap_ahead=m["gap_ahead"],
                gap_behind=m["gap_behind"], merged_ahead_of=m["merged_ahead_of"], merged_behind=m["merged_behind"],
                mean_speed=m["mean_speed"], mean_jerk=m["mean_jerk"], mean_angular_jerk=m["mean_angular_jerk"],
                min_distance=m["min_distance"], min_gap=m["min_gap"], min_ttc=m["min_ttc"], fallbacks=ep.fallbacks,
                safety_interventions=ep.safety_interventions,
                constraint_violation=max(ep.violation, default=0.0), planner_ms=ms, wall_s=wall,
                agent_phi=ep.agent_phi, agent_defensive=ep.agent_defensive, phi_mean=phi, phi2_ranking=ranking,
                candidate=np.array(ep.candidate, dtype=int), dt=self.objective.dt, target_lane_y=ep.lane_y,
                origin_lane_y=ep.origin_y, lane_width=ep.lane_width, batch_id=self.batch_id,
                p_defensive=np.round(p_def, 4) if ep.threshold is not None else np.zeros((0, n)),  # 4: results lines
                defensive=truth if ep.threshold is not None else np.zeros((0, n), dtype=bool), **est,
                timing={k: round(v, 6) for k, v in self._timing.items()}, trajectory=traj))
        return out

    def run(self, seeds: Sequence[int], max_steps: Optional[int] = None) -> list[EpisodeResult]:
        """Reset with ``seeds``, step until every episode has ended (crash, the env's
        time limit, or ``max_steps``), close the envs and return the results."""
        self.reset(seeds, max_steps)
        try:
            while self.step():
                pass
            return self.results()
        finally:
            for ep in self.episodes:
                ep.env.close()


def _stop_arc(env, route) -> float:
    """[m] The route's stop line along it (:meth:`SceneEnv.route_stop`), NaN where there is none."""
    stop = env.route_stop() if route is not None else None
    return math.nan if stop is None else float(stop)


def run_episodes(scene: str | Sequence[str], planner_cfg: PlannerConfig, seeds: Sequence[int] = (0,),
                 loop: Optional[LoopConfig] = None, *, max_steps: Optional[int] = None,
                 batch_size: Optional[int] = None, record: bool = True, render: bool = False,
                 predictor: Optional[Predictor] = None, env_overrides: Optional[dict] = None,
                 dtype=torch.float32, device="cpu") -> list[EpisodeResult]:
    """Run one episode per seed of ``scene`` (or of each scene, one per seed) in
    closed loop, ``batch_size`` episodes per batch (None: all at once), with the
    loop's settings ``loop`` (default ``LoopConfig()``, as ``torchprobe run``).
    The other arguments are :class:`ClosedLoop`'s.

    Returns the results in the order of the seeds.
    """
    seeds = list(seeds)
    scenes = [scene] * len(seeds) if isinstance(scene, str) else list(scene)
    if len(scenes) != len(seeds):
        raise ValueError(f"scene: expected one scene or {len(seeds)} (one per seed), got {len(scenes)}")
    step = batch_size or max(len(seeds), 1)
    out: list[EpisodeResult] = []
    for k in range(0, len(seeds), step):
        runner = ClosedLoop(scenes[k:k + step], planner_cfg, loop, predictor=predictor, env_overrides=env_overrides,
                            record=record, render=render, dtype=dtype, device=device)
        out.extend(runner.run(seeds[k:k + step], max_steps))
    return out
