"""A probing-planner controller for any highway-env env with continuous actions.

Each ``act(env)`` (10 Hz)::

    road --HistoryBuffer (every vehicle, by identity)--> N nearest agents, stable slots
         --observe / to_observation--> SceneObservation --predictor--> GaussianMixture
         --update_belief--> ParticleBelief (φ̂ per agent)
    route --RouteTracker--> reference candidates along the lanes (go / slow / stop)
    Planner.plan (warm start) --(a, ω)--> action_from_controls --> [-1, 1]² action

Prediction, belief update and plan are the closed loop's own code
(:class:`~torchprobe.runner.pipeline.PlanningPipeline`, one row here); this module
adds the agent slots, the route and the action mapping.

It reads the env's own state (``env.unwrapped.road`` and ``.vehicle``), never
its observation, so it works under any observation config. Agents: every vehicle
but the ego keeps its history (up to ``track_capacity`` of them, nearest first),
so an agent that comes within the N nearest brings its observed past; the N
nearest (centre to centre) fill N slots, keeping their slot while they stay
among the nearest. A vehicle new to a slot starts with a fresh predictor state
and the belief it had when it last held a slot (else the prior).

Nothing non-finite reaches the vehicle: a planner fallback, a non-finite plan
or any exception inside ``act`` (unless ``raise_errors``) gives a straight
braking action within the bounds, reported in ``last.fallback_reason`` /
``last_fallback``.

The action mapping (:func:`action_from_controls`) inverts highway-env's
kinematic bicycle (``Vehicle.step``: ψ̇ = v sin β / (L/2), β = atan(½ tan δ)) at
the mean speed of the control step's simulation sub-steps, so that over one
step the heading changes by ω dt and the speed by a dt (exact while neither is
clipped). With ``"dynamical": True`` (``intersection-v1``'s default) the ego is
highway-env's ``BicycleVehicle``, a tyre-force bicycle with yaw inertia and
lateral slip: the same steering gives the same yaw rate in steady state to
first order (its axles are equal and so are their cornering stiffnesses: a
neutral-steer car, ψ̇ = v δ / L, as the kinematic model for small δ), but the
yaw rate follows a steering change with a lag of a few tenths of a second, the
velocity slips sideways off the heading, and below 1 m/s its lateral dynamics are
damped to standstill (it does not turn). The planner's model knows none of
that. Measured on intersection-v1 (tests/control), holding a constant command
from straight driving: at 8 m/s the yaw rate reaches 85 % of ω after one step
and ω within 0.5 % after five; at 3 m/s 53-86 % after one step, and it settles
up to 4.5 % above ω (0.418 for 0.4 rad/s; ω from 0.1 to 0.4). The planner sees the resulting heading and
course each step and replans from them.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np
import torch

from ..config import ConfigError, PlannerConfig, from_dict, to_dict
from ..envs.observe import HistoryBuffer, observe, vehicle_state
from ..planner import Planner, PlanResult
from ..predictors import Predictor, make_predictor
from ..runner.belief_update import initial_belief
from ..runner.closed_loop import to_observation
from ..runner.pipeline import PlanningPipeline, RowState
from ..runner.reference import ReferenceConfig, candidate_costs
from ..types import GaussianMixture, ParticleBelief
from .config import ControllerConfig
from .road import RouteTracker, route_reference_candidates

Tensor = torch.Tensor
log = logging.getLogger(__name__)

#: [m/s] below this mean speed over a step the steering has no effect and is set to 0.
STANDSTILL_SPEED = 1e-3


# --------------------------------------------------------------------------- the action mapping


def continuous_action_type(env):
    """The env's ``ContinuousAction`` action type; TypeError for any other."""
    from highway_env.envs.common.action import ContinuousAction, DiscreteAction

    at = getattr(getattr(env, "unwrapped", env), "action_type", None)
    if not isinstance(at, ContinuousAction) or isinstance(at, DiscreteAction):
        raise TypeError(f"ProbingController needs highway-env's ContinuousAction, got {type(at).__name__}; "
                        'configure the env with {"action": {"type": "ContinuousAction"}} '
                        "(torchprobe.control.stock_config does)")
    return at


def control_period(env) -> tuple[int, float]:
    """(sub-steps per env.step, sub-step [s]): highway-env simulates
    ``int(simulation_frequency // policy_frequency)`` steps of 1 / simulation_frequency."""
    c = getattr(env, "unwrapped", env).config
    sim, pol = float(c["simulation_frequency"]), float(c["policy_frequency"])
    return max(int(sim // pol), 1), 1.0 / sim


def action_from_controls(env, acceleration: float, yaw_rate: float) -> np.ndarray:
    """The env's normalised action for the ego to accelerate at ``acceleration``
    [m/s²] and turn at ``yaw_rate`` [rad/s] over the next ``env.step``.

    Uses the env's own action config (``acceleration_range``, ``steering_range``,
    ``longitudinal`` / ``lateral``) and its simulation sub-steps. The acceleration
    is held to what stops the car at 0 m/s within the step (highway-env would
    reverse it; the planner's model stops at 0). The steering inverts the
    kinematic bicycle at the step's mean speed v̄ over its sub-steps:
    sin β = ω (L/2) / v̄ (clipped to ±1: the tightest turn there is),
    δ = atan(2 tan β); at a standstill δ = 0. Both are clipped to the ranges.

    Returns float32 (2,) [acceleration, steering] in [-1, 1] (or (1,) for an
    action type with one of them only).
    """
    at = continuous_action_type(env)
    u = env.unwrapped
    ego = u.vehicle
    n, h = control_period(u)
    v = float(ego.speed)
    a_lo, a_hi = (float(x) for x in at.acceleration_range)
    d_lo, d_hi = (float(x) for x in at.steering_range)
    a = float(acceleration) if math.isfinite(acceleration) else a_lo
    # stop at 0, not reverse (1e-6: the float32 action must not round below it)
    a = max(a, (max(float(getattr(ego, "MIN_SPEED", 0.0)), 0.0) - v) / (n * h) + 1e-6)
    a = min(max(a, a_lo), a_hi)
    v_mean = v + a * h * (n - 1) / 2.0  # mean of the sub-steps' speeds v + a h i, i = 0..n-1
    w = float(yaw_rate) if math.isfinite(yaw_rate) else 0.0
    if v_mean < STANDSTILL_SPEED:
        delta = 0.0
    else:
        sin_beta = min(max(w * 0.5 * float(ego.LENGTH) / v_mean, -1.0), 1.0)
        delta = math.atan(2.0 * math.tan(math.asin(sin_beta)))
    delta = min(max(delta, d_lo), d_hi)
    lon = 2.0 * (a - a_lo) / (a_hi - a_lo) - 1.0
    lat = 2.0 * (delta - d_lo) / (d_hi - d_lo) - 1.0
    out = [x for x, on in ((lon, at.longitudinal), (lat, at.lateral)) if on]
    return np.clip(np.array(out, dtype=np.float64), -1.0, 1.0).astype(np.float32)


def ego_state(vehicle) -> np.ndarray:
    """[x, y, course, speed] of the ego, float64 (4,), the state the planner plans from.

    The course is the direction the car moves in, not its body heading: highway-env's
    kinematic bicycle moves its centre along ψ + β (β = atan(½ tan δ) of the steering
    now), the dynamical one along ψ + atan(lateral speed / speed). The planner's
    model moves along its heading; given the body heading, it would not see the
    car slip to the inside of every curve (β ≈ 0.1 rad on the roundabout's ring
    at 8.5 m/s: 0.9 m/s sideways), and the ego settled 1.8 m inside the ring's lane
    centre. The course turns at the body's yaw rate while the steering is held.
    """
    x, y, heading, speed = vehicle_state(vehicle)
    if hasattr(vehicle, "lateral_speed"):  # BicycleVehicle
        slip = math.atan2(float(vehicle.lateral_speed), max(abs(float(vehicle.speed)), 1e-6))
    else:
        delta = float((getattr(vehicle, "action", None) or {}).get("steering", 0.0) or 0.0)
        slip = math.atan(0.5 * math.tan(delta)) if math.isfinite(delta) else 0.0
    course = (heading + slip + math.pi) % (2 * math.pi) - math.pi
    return np.array([x, y, course, speed], dtype=float)


def braking_action(env, decel: float) -> np.ndarray:
    """A straight braking action at ``decel`` [m/s²] (within the env's range); the
    last resort returns the range's full braking, steering centred."""
    try:
        return action_from_controls(env, -abs(float(decel)), 0.0)
    except Exception:  # noqa: BLE001 - the env itself is broken: still a finite action
        at = getattr(getattr(env, "unwrapped", env), "action_type", None)
        size = int(getattr(at, "size", 2) or 2)
        out = np.zeros(size, dtype=np.float32)
        if getattr(at, "longitudinal", True):
            out[0] = -1.0
        return out


# --------------------------------------------------------------------------- diagnostics


@dataclass
class ControlStep:
    """What one ``act()`` did (``controller.last``).

    Fields:
        action: what ``act`` returned (the env's action, in [-1, 1]).
        controls: (2,) [a m/s², ω rad/s] the command the action was mapped from.
        result: the planner's :class:`PlanResult` (None where act failed before it).
        reference: (C, T+1, 4) the reference candidates (None where not built).
        prediction: the predictor's mixture given to the planner (N slots).
        agents: the vehicle in each of the N slots (None: padding).
        phi: (N, D) the belief's posterior mean φ̂ per slot (padding rows: the prior's).
        agent_mask: (N,) which slots hold an agent.
        chosen: index of the reference candidate the planner chose (-1: none).
        fell_back: the action is the braking fallback.
        fallback_reason: why (None when it is not).
        safety_intervened: the planner's safety layer replaced the solved plan.
        progress: [m] distance along the route since reset.
        timing: ms per stage (observe, predict, belief, reference, plan, total).
    """

    action: np.ndarray
    controls: np.ndarray
    result: Optional[PlanResult] = None
    reference: Optional[np.ndarray] = None
    prediction: Optional[GaussianMixture] = None
    agents: list = field(default_factory=list)
    phi: Optional[np.ndarray] = None
    agent_mask: Optional[np.ndarray] = None
    chosen: int = -1
    fell_back: bool = False
    fallback_reason: Optional[str] = None
    safety_intervened: bool = False
    progress: float = 0.0
    timing: dict = field(default_factory=dict)

    def agent_phi(self) -> list[tuple[Any, np.ndarray]]:
        """(vehicle, φ̂ (D,)) for each real agent, in slot order."""
        if self.phi is None:
            return []
        return [(v, self.phi[i]) for i, v in enumerate(self.agents) if v is not None]


# --------------------------------------------------------------------------- state helpers


def _reset_slots(state: Any, fresh: Any, changed: Tensor) -> Any:
    """``state`` with the slots ``changed (N,)`` of every (1, N, ...) tensor taken
    from ``fresh`` (a predictor's ``init_state(1, N)``): a new vehicle in a slot
    does not inherit the memory of the one before."""
    if state is None or fresh is None:
        return state
    if isinstance(state, torch.Tensor):
        N = changed.shape[0]
        if state.dim() >= 2 and state.shape[:2] == (1, N) and isinstance(fresh, torch.Tensor) \
                and fresh.shape == state.shape:
            m = changed.to(state.device).view(1, N, *([1] * (state.dim() - 2)))
            return torch.where(m, fresh.to(state.device, state.dtype), state)
        return state
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        kw = {f.name: _reset_slots(getattr(state, f.name), getattr(fresh, f.name, None), changed)
              for f in dataclasses.fields(state) if f.init}
        return dataclasses.replace(state, **kw)
    if isinstance(state, tuple) and hasattr(state, "_fields"):
        return type(state)(*(_reset_slots(a, b, changed) for a, b in zip(state, fresh)))
    if isinstance(state, (list, tuple)):
        return type(state)(_reset_slots(a, b, changed) for a, b in zip(state, fresh))
    if isinstance(state, dict):
        return {k: _reset_slots(v, fresh.get(k), changed) for k, v in state.items()}
    return state


def assign_slots(slots: list, chosen: list) -> tuple[list, list[bool]]:
    """Stable slot assignment: vehicles of ``chosen`` already in ``slots`` keep
    theirs, the others take the free ones in order; slots whose vehicle is not
    chosen are freed. Returns the new slots and which slots changed vehicle."""
    keep = [v if v is not None and any(v is c for c in chosen) else None for v in slots]
    for c in chosen:
        if not any(c is v for v in keep):
            keep[keep.index(None)] = c
    return keep, [a is not b for a, b in zip(slots, keep)]


# --------------------------------------------------------------------------- the controller


class ProbingController:
    """The probing planner as a controller for a highway-env env (continuous actions).

    Example:
        env = gymnasium.make("highway-v0", config=stock_config("highway-v0"))
        ctrl = ProbingController(PlannerConfig(name="probing"), predictor="glk_speed", num_agents=8)
        obs, info = env.reset(seed=0)
        ctrl.reset(env)
        while not done:
            obs, reward, term, trunc, info = env.step(ctrl.act(env))
            print(ctrl.last.controls, ctrl.last.phi[:, 1])      # (a, ω); φ̂₂ per slot

    Args:
        planner_cfg: the planner (default ``PlannerConfig()``); its objective's dt
            must equal the env's control period, its horizon sets T. With
            ``utility_frame="reference"`` (default) its utility is tracked in the
            reference's frame (``self.planner_cfg`` is the config used).
        predictor: a registered predictor name (default ``config.predictor``) or a
            :class:`Predictor` with the planner's horizon and dt.
        config: a :class:`ControllerConfig`; ``**options`` override its fields
            (``num_agents=4``, ``desired_speed=20.0``, ...).
    """

    def __init__(self, planner_cfg: Optional[PlannerConfig] = None, predictor: str | Predictor | None = None,
                 config: Optional[ControllerConfig] = None, **options):
        base = config or ControllerConfig()
        if not isinstance(base, ControllerConfig):
            raise ConfigError(f"config: expected a ControllerConfig, got {type(base).__name__}")
        if isinstance(predictor, str):
            options["predictor"] = predictor
        if options:
            data = to_dict(base)
            data.update({k: (to_dict(v) if dataclasses.is_dataclass(v) else v) for k, v in options.items()})
            base = from_dict(ControllerConfig, data, "ControllerConfig")
        self.config: ControllerConfig = base
        cfg = planner_cfg or PlannerConfig()
        if base.utility_frame == "reference" and cfg.objective.utility.frame != "reference":
            # a stock route runs in any direction: along / across it, not world x / y
            cfg = dataclasses.replace(cfg, objective=dataclasses.replace(
                cfg.objective, utility=dataclasses.replace(cfg.objective.utility, frame="reference")))
        self.planner_cfg = cfg
        planner = Planner(cfg)
        self.objective = cfg.effective_objective()
        T, dt = self.objective.horizon, self.objective.dt
        self.dtype = torch.float64 if base.dtype == "float64" else torch.float32
        self.device = torch.device(base.device)
        self.predictor = predictor if isinstance(predictor, Predictor) else make_predictor(
            base.predictor, horizon=T, dt=dt)
        if self.predictor.horizon != T or abs(self.predictor.dt - dt) > 1e-9:
            raise ConfigError(f"predictor: horizon {self.predictor.horizon} / dt {self.predictor.dt} do not match "
                              f"the planner's {T} / {dt}")
        # predict -> belief -> plan: the closed loop's own pipeline, on one row
        self.pipeline = PlanningPipeline(planner, self.predictor, base.belief, base.mode_probs,
                                         dtype=self.dtype, device=self.device)
        self.observer: Optional[Predictor] = self.pipeline.observer
        self._ref_cfg = ReferenceConfig(progress_weight=base.progress_weight, switch_cost=base.switch_cost)
        self._road = None
        self.rows: Optional[RowState] = None
        self.last: Optional[ControlStep] = None
        self.route: Optional[RouteTracker] = None
        self._warned: set = set()

    # ------------------------------------------------------------------ episode

    @property
    def planner(self) -> Planner:
        """The planner the pipeline calls (assignable: a replacement takes over at the next ``act``)."""
        return self.pipeline.planner

    @planner.setter
    def planner(self, planner: Planner) -> None:
        self.pipeline.planner = planner

    @property
    def belief(self) -> Optional[ParticleBelief]:
        """The belief over the N agent slots' φ, particles (1, N, M, D) (None before ``reset``)."""
        return None if self.rows is None else self.rows.belief

    @property
    def last_fallback(self) -> Optional[str]:
        """Why the last action was the braking fallback (None: it was planned)."""
        return None if self.last is None else self.last.fallback_reason

    def reset(self, env, seed: Optional[int] = None) -> None:
        """Start an episode on ``env`` (after ``env.reset``): checks the action type
        and the control period, plans the route, clears agents and belief.
        ``act`` calls it by itself when it sees a new road (the env was reset)."""
        u = env.unwrapped
        continuous_action_type(u)
        n, h = control_period(u)
        dt = self.objective.dt
        if abs(n * h - dt) > 1e-9:
            raise ValueError(f"env: one env.step simulates {n} x {h:g} s = {n * h:g} s, the planner's dt is {dt:g} s; "
                             f"configure the env with policy_frequency {1 / dt:g} and a simulation_frequency that "
                             f"is a multiple of it (torchprobe.control.stock_config does)")
        c = self.config
        N = c.num_agents
        self._road = u.road
        self._dt = dt
        self.buffer = HistoryBuffer(c.track_capacity, c.history_length)
        destination = c.destination
        if destination is not None and destination not in u.road.network.graph:
            raise ValueError(f"destination: {destination!r} is not a node of the road network; nodes: "
                             f"{', '.join(sorted(u.road.network.graph))}")
        if destination is None and not getattr(u.vehicle, "route", None):
            destination = u.config.get("destination") or None
        self.route = RouteTracker(u.road.network, u.vehicle, destination)
        if destination is not None and len(self.route.roads) == 1 and u.vehicle.lane_index[1] != destination:
            self._warn("route", f"no route from {u.vehicle.lane_index} to {destination!r}: following the lanes")
        self._gen = torch.Generator(device=self.device).manual_seed(int(c.seed if seed is None else seed))
        self._slots: list = [None] * N
        self._stash: dict[int, tuple] = {}
        self.rows = self.pipeline.initial_state(N, [self._gen])
        self._pred_fresh, self._obs_fresh = self.rows.pred_state, self.rows.obs_state  # a new slot's states
        self.last = None

    # ------------------------------------------------------------------ one step

    def act(self, env) -> np.ndarray:
        """The action for the env's current state (call once per ``env.step``).

        Never raises inside an episode (unless ``raise_errors``): anything that
        fails gives a straight braking action, reported in ``last_fallback``."""
        u = env.unwrapped
        if u.road is not self._road:
            self.reset(env)  # configuration errors raise here, before any episode runs
        try:
            return self._act(u)
        except Exception as e:  # noqa: BLE001 - brake and report, never crash the vehicle
            if self.config.raise_errors:
                raise
            reason = f"{type(e).__name__}: {e}"
            self._warn(type(e).__name__, f"act() failed, braking: {reason}")
            action = braking_action(u, self.pipeline.fallback_decel)
            self.last = ControlStep(action=action, controls=np.array([-self.pipeline.fallback_decel, 0.0]), fell_back=True,
                                    fallback_reason=reason, agents=list(self._slots),
                                    progress=self.route.progress if self.route is not None else 0.0)
            self.rows.forget_plan()  # start afresh: nothing was planned
            return action

    __call__ = act

    def policy(self, env) -> Callable[..., np.ndarray]:
        """A ``policy(obs) -> action`` for ``env`` (the observation is not used: the
        controller reads the road)."""
        return lambda obs=None: self.act(env)

    def _act(self, u) -> np.ndarray:
        c, oc = self.config, self.objective
        T, dt = oc.horizon, oc.dt
        kw = dict(dtype=self.dtype, device=self.device)
        timing: dict[str, float] = {}
        t0 = tick = time.perf_counter()

        # agents: every vehicle's history, the N nearest in stable slots
        self.buffer.record_env(u)
        if c.prefill_history:
            self.buffer.backfill(dt)
        tracked = self.buffer.vehicles
        ego_xy = np.asarray(u.vehicle.position, dtype=float)
        on_road = {id(v) for v in u.road.vehicles}  # (the buffer records once per simulation step)
        present = [i for i, v in enumerate(tracked) if v is not None and id(v) in on_road]
        present.sort(key=lambda i: float(np.hypot(*(np.asarray(tracked[i].position, float) - ego_xy))))
        chosen = [tracked[i] for i in present[: c.num_agents]]
        slots, changed_list = assign_slots(self._slots, chosen)
        changed = torch.tensor(changed_list, dtype=torch.bool, device=self.device)
        index = {id(v): i for i, v in enumerate(tracked) if v is not None}
        arrays = observe(u, self.buffer, record=False, slots=[None if v is None else index[id(v)] for v in slots])
        ego_np = ego_state(u.vehicle)
        arrays["ego"] = ego_np[None]
        obs = to_observation(arrays, **kw)
        if bool(changed.any()):
            self._new_agents(changed_list, self._slots, slots, tracked)
        self._slots = slots  # only now: an exception before leaves slots and belief rows matching
        tick = self._lap(timing, "observe", tick)

        rows, pipe = self.rows, self.pipeline
        pred = pipe.predict(rows, obs)
        tick = self._lap(timing, "predict", tick)
        pipe.update(rows, obs, pred, [self._gen], vehicle_length=float(u.vehicle.LENGTH),
                    vehicle_width=float(u.vehicle.WIDTH), exclude=changed[None])
        mean = pipe.belief_mean(rows)
        tick = self._lap(timing, "belief", tick)

        # the reference along the route
        self.route.update(u.vehicle)
        desired = c.desired_speed
        if desired is None:
            target = getattr(u.vehicle, "target_speed", None)
            desired = float(target) if target is not None and math.isfinite(float(target)) and target > 0 else None
        yaw_max = c.yaw_rate_margin * min(abs(b) for b in self.planner_cfg.yaw_rate_bounds)
        ref_np, cap = route_reference_candidates(
            self.route, ego_np, T, dt, desired, c.speed_fractions, c.speed_accel,
            -self.planner_cfg.accel_bounds[0], c.lateral_time, c.max_lateral_accel, max(yaw_max, 1e-3))
        reference = torch.as_tensor(ref_np[None], **kw)  # (1, C, T+1, 4)
        lim = getattr(self.route.lane(self.route.k), "speed_limit", None)
        v_bar = desired if desired is not None else (float(lim) if lim is not None else max(float(ego_np[3]), 1.0))
        cand_cost = None
        if reference.shape[1] > 1 and (c.progress_weight > 0 or c.switch_cost > 0):
            covered = (reference[:, :, 1:, :2] - reference[:, :, :-1, :2]).norm(dim=-1).sum(-1)  # (1, C)
            cand_cost = candidate_costs(reference, covered.amax(-1), rows.chosen, self._ref_cfg)
        tick = self._lap(timing, "reference", tick)

        step = pipe.plan(rows, obs, pred.out.mixture, reference, v_bar, cand_cost)
        tick = self._lap(timing, "plan", tick)

        result = step.result
        reason = None
        if bool(step.non_finite.any()):
            reason = "non-finite plan, braking"
        elif bool(step.fell_back.any()):
            reason = "planner: non-finite solve, braking plan"
        a, w = (float(x) for x in step.controls[0, 0].cpu().double())
        action = action_from_controls(u, a, w)
        if not np.all(np.isfinite(action)):
            action, a, w = braking_action(u, self.pipeline.fallback_decel), -self.pipeline.fallback_decel, 0.0
            reason = "non-finite action, braking"
        si = result.diagnostics.safety_intervened
        pipe.commit(rows, step)
        timing["total"] = 1000.0 * (time.perf_counter() - t0)
        self.last = ControlStep(
            action=action, controls=np.array([a, w]), result=result, reference=ref_np, prediction=step.mixture,
            agents=list(self._slots), phi=mean[0].detach().cpu().double().numpy(),
            agent_mask=obs.agent_mask[0].cpu().numpy(), chosen=int(step.chosen[0]), fell_back=reason is not None,
            fallback_reason=reason, safety_intervened=bool(si is not None and bool(si.any())),
            progress=self.route.progress, timing=timing)
        return action

    # ------------------------------------------------------------------ helpers

    def _new_agents(self, changed: list[bool], prev: list, slots: list, tracked: list) -> None:
        """Slots that changed vehicle: stash the belief of the vehicle that left (while
        it is still on the road), restore or draw the newcomer's, and give it a
        fresh predictor state."""
        on_road = {id(v) for v in tracked if v is not None}
        self._stash = {k: s for k, s in self._stash.items() if k in on_road}
        rows = self.rows
        particles, log_w = rows.belief.particles.clone(), rows.belief.log_weights.clone()
        for i, ch in enumerate(changed):
            if not ch:
                continue
            old, new = prev[i], slots[i]
            if old is not None and id(old) in on_road:
                self._stash[id(old)] = (old, particles[0, i].clone(), log_w[0, i].clone())
            kept = self._stash.pop(id(new), None) if new is not None else None
            if kept is not None and kept[0] is new:
                particles[0, i], log_w[0, i] = kept[1], kept[2]
            else:
                fresh = initial_belief(self.config.belief, 1, [self._gen], dtype=self.dtype, device=self.device)
                particles[0, i], log_w[0, i] = fresh.particles[0, 0], fresh.log_weights[0, 0]
        rows.belief = ParticleBelief(particles, log_w)
        mask = torch.tensor(changed, dtype=torch.bool, device=self.device)
        rows.pred_state = _reset_slots(rows.pred_state, self._pred_fresh, mask)
        rows.obs_state = _reset_slots(rows.obs_state, self._obs_fresh, mask)

    @staticmethod
    def _lap(timing: dict, key: str, since: float) -> float:
        now = time.perf_counter()
        timing[key] = 1000.0 * (now - since)
        return now

    def _warn(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)
