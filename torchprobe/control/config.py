"""The settings of :class:`torchprobe.control.ProbingController`, as one frozen config.

Where a concept already has a default in the closed loop (the predictor, the
belief, the history, the mode probabilities, the route candidates' speeds), the
default here *is* that one (read from :class:`~torchprobe.runner.config.LoopConfig`
and :class:`~torchprobe.runner.reference.ReferenceConfig`), so that the two never
drift apart.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from ..config import BeliefConfig, CheckedConfig, ConfigError
from ..runner.config import LoopConfig
from ..runner.reference import ReferenceConfig

_LOOP = LoopConfig()
_REF = ReferenceConfig()


@dataclass(frozen=True)
class ControllerConfig(CheckedConfig):
    """How the controller reads a highway-env road and turns it into planner inputs.

    Agents:
        num_agents: N, the nearest agents (centre to centre) handed to the
            predictor and the planner each step; fewer are padded, more are cut.
        track_capacity: how many vehicles have their history kept (keyed by the
            vehicle object); beyond it the nearest are kept. Larger than N so that
            an agent that comes within the N nearest brings its observed past.
        history_length: H, observed steps given to the predictor (LoopConfig's).
        prefill_history: a vehicle's steps before it was first seen are filled by
            running its first state backwards at constant velocity (LoopConfig's
            reason: without it the first plans see one point per agent, the
            predictor's wide fallback, and brake for everyone; the stock envs
            spawn vehicles at a steady speed too).
        predictor: a registered predictor name (LoopConfig's default), used when
            no :class:`~torchprobe.predictors.Predictor` instance is given.
        belief: the particle belief's prior and filter (LoopConfig's default).
        mode_probs: the probabilities the planner weighs the modes by: auto /
            belief / predictor (as in the closed loop).

    Route and reference:
        destination: a road-network node the ego drives to (its route is
            planned once per episode with ``road.network.shortest_path``). None:
            the ego vehicle's own ``route`` if it has one, else the env config's
            ``"destination"`` (intersection), else wherever the lanes lead
            (``road.network.next_lane``).
        desired_speed: [m/s] None: the ego's ``target_speed`` if it has one, else
            each lane's speed limit along the route.
        speed_fractions: one reference candidate per target speed, as fractions
            of the desired speed (go / slow / stop: ReferenceConfig.route_speeds).
        speed_accel: [m/s²] largest speed change per second of a candidate's
            speed profile (ReferenceConfig.route_accel); also the braking the
            profile plans with ahead of a curve or a lower speed limit.
        lateral_time: [s] the ego's offset from the lane centre eases to 0 over
            this (ReferenceConfig.lateral_time).
        max_lateral_accel: [m/s²] the reference slows for curves so that v² κ
            stays below this.
        yaw_rate_margin: [-] ... and v κ below this fraction of the planner's
            yaw-rate bound: a curve the planner cannot turn at the reference speed
            (the roundabout's 20 m ring at its 20 m/s limit asks for 1 rad/s, the
            bound is 0.5) would pull it off the lane.
        progress_weight: [cost / m] selection cost per metre a candidate falls
            short of the fastest one; switch_cost: [cost] for choosing another
            candidate than at the last step. The intersection preset's values
            for the same go / slow / stop candidates
            (``configs/scene_intersection.yaml``: standing still at "stop" is
            otherwise free, and the choice was measured without hysteresis).
        utility_frame: "reference": the planner tracks the reference in its own
            frame (along / across the lane heading), because a stock route runs in
            any direction (world x / y weights are only right along +x); the
            controller sets ``planner.objective.utility.frame`` so. "planner":
            keep the planner config's frame as given.

    Run:
        seed: the belief's random generator (``reset(env, seed=...)`` overrides).
        device, dtype: of every tensor (highway-env itself is numpy float64).
        raise_errors: re-raise an exception inside ``act()`` instead of braking
            and reporting it (for debugging; off in use).
    """

    num_agents: int = 8
    track_capacity: int = 64
    history_length: int = _LOOP.history_length
    prefill_history: bool = _LOOP.prefill_history
    predictor: str = _LOOP.predictor
    belief: BeliefConfig = field(default_factory=lambda: LoopConfig().belief)
    mode_probs: Literal["auto", "belief", "predictor"] = _LOOP.mode_probs
    destination: Optional[str] = None
    desired_speed: Optional[float] = None
    speed_fractions: tuple[float, ...] = _REF.route_speeds
    speed_accel: float = _REF.route_accel
    lateral_time: float = _REF.lateral_time
    max_lateral_accel: float = 3.0
    yaw_rate_margin: float = 0.8
    progress_weight: float = 2.0
    switch_cost: float = 0.0
    utility_frame: Literal["reference", "planner"] = "reference"
    seed: int = 0
    device: str = "cpu"
    dtype: Literal["float32", "float64"] = "float32"
    raise_errors: bool = False

    def check(self, path: str) -> None:
        if self.num_agents < 0:
            raise ConfigError(f"{path}.num_agents: expected an integer >= 0, got {self.num_agents}")
        if self.track_capacity < max(self.num_agents, 1):
            raise ConfigError(f"{path}.track_capacity: expected an integer >= num_agents ({self.num_agents}) "
                              f"and >= 1, got {self.track_capacity}")
        if self.history_length < 2:
            raise ConfigError(f"{path}.history_length: expected an integer >= 2, got {self.history_length}")
        if not self.predictor.strip():
            raise ConfigError(f"{path}.predictor: expected a predictor name, got {self.predictor!r}")
        if self.destination is not None and not self.destination.strip():
            raise ConfigError(f"{path}.destination: expected a road-network node or null, got {self.destination!r}")
        if self.desired_speed is not None and not self.desired_speed > 0:
            raise ConfigError(f"{path}.desired_speed: expected a value > 0 or null, got {self.desired_speed}")
        f = self.speed_fractions
        if not f or any(not 0 <= x <= 2 for x in f):
            raise ConfigError(f"{path}.speed_fractions: expected fractions in [0, 2], got {list(f)}")
        for name in ("speed_accel", "lateral_time", "max_lateral_accel"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{path}.{name}: expected a value > 0, got {getattr(self, name)}")
        if not 0 < self.yaw_rate_margin <= 1:
            raise ConfigError(f"{path}.yaw_rate_margin: expected a value in (0, 1], got {self.yaw_rate_margin}")
        for name in ("progress_weight", "switch_cost"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{path}.{name}: expected a value >= 0, got {getattr(self, name)}")
        if not self.device.strip():
            raise ConfigError(f"{path}.device: expected a torch device name, got {self.device!r}")
